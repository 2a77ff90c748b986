//! Just enough of the Chrome DevTools Protocol, over `--remote-debugging-pipe` (JSON messages
//! separated by NUL on fds 3 and 4), to read a live page's DOM at a moment the test chooses:
//! `--dump-dom` cannot, since a page with an open event stream never finishes loading.

use std::fs::File;
use std::io::{BufRead, BufReader, Write};
use std::os::fd::FromRawFd;
use std::os::unix::process::CommandExt;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use serde_json::{Value, json};

/// How the tests start Chromium: headless, and without the background traffic (update checks,
/// sync, QUIC) that a machine with a closed network refuses, many connections at a time.
pub const FLAGS: &[&str] = &[
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--no-first-run",
    "--disable-quic",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
];

pub struct Browser {
    child: Child,
    /// Where the browser's own messages go, quoted when it stops answering.
    stderr: std::path::PathBuf,
    to: File,
    from: BufReader<File>,
    next_id: u64,
}

fn pipe() -> (i32, i32) {
    let mut fds = [0; 2];
    // SAFETY: `fds` is a valid array of two ints for pipe2 to fill.
    assert_eq!(unsafe { libc::pipe2(fds.as_mut_ptr(), libc::O_CLOEXEC) }, 0);
    (fds[0], fds[1])
}

impl Browser {
    pub fn start(path: &str, profile: &std::path::Path) -> Browser {
        let (to_read, to_write) = pipe();
        let (from_read, from_write) = pipe();
        let mut cmd = Command::new(path);
        cmd.args(FLAGS)
            .args(["--remote-debugging-pipe", "--window-size=1280,1800"])
            .arg(format!("--user-data-dir={}", profile.display()))
            .arg("about:blank")
            .stdout(Stdio::null())
            .stderr(File::create(profile.join("chromium.stderr")).unwrap());
        // SAFETY: only async-signal-safe fcntl/dup2 calls between fork and exec. The ends are
        // first copied above fd 10 (close-on-exec), because pipe2 may have returned 3 or 4
        // itself: dup2(4, 4) would keep close-on-exec set, and dup2(to_read, 3) could close
        // `from_write` before it is moved. dup2 onto 3 and 4 then clears close-on-exec there,
        // so the browser inherits exactly fds 3 and 4.
        unsafe {
            cmd.pre_exec(move || {
                let read_end = libc::fcntl(to_read, libc::F_DUPFD_CLOEXEC, 10);
                let write_end = libc::fcntl(from_write, libc::F_DUPFD_CLOEXEC, 10);
                if read_end < 0
                    || write_end < 0
                    || libc::dup2(read_end, 3) < 0
                    || libc::dup2(write_end, 4) < 0
                {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
        let child = cmd.spawn().unwrap();
        // SAFETY: the parent owns these ends from here on; the child's copies were closed on exec.
        let (to, from) = unsafe {
            libc::close(to_read);
            libc::close(from_write);
            (File::from_raw_fd(to_write), File::from_raw_fd(from_read))
        };
        Browser {
            stderr: profile.join("chromium.stderr"),
            child,
            to,
            from: BufReader::new(from),
            next_id: 1,
        }
    }

    /// Sends a command (to a page's session when given) and waits for its answer.
    pub fn call(&mut self, method: &str, params: Value, session: Option<&str>) -> Value {
        let id = self.next_id;
        self.next_id += 1;
        let mut msg = json!({ "id": id, "method": method, "params": params });
        if let Some(s) = session {
            msg["sessionId"] = json!(s);
        }
        let mut framed = msg.to_string().into_bytes();
        framed.push(0);
        if let Err(e) = self.to.write_all(&framed) {
            panic!(
                "{method}: the browser stopped reading ({e}): {}",
                self.said()
            );
        }
        loop {
            let mut raw = Vec::new();
            self.from.read_until(0, &mut raw).unwrap();
            assert!(
                !raw.is_empty(),
                "the browser closed its pipe: {}",
                self.said()
            );
            raw.pop();
            let reply: Value = serde_json::from_slice(&raw).unwrap();
            if reply["id"] == id {
                assert!(reply.get("error").is_none(), "{method}: {reply}");
                return reply["result"].clone();
            }
        }
    }

    /// The browser's exit status, if it has exited, and what it wrote to stderr.
    fn said(&mut self) -> String {
        let status = self.child.try_wait().ok().flatten();
        let stderr = std::fs::read_to_string(&self.stderr).unwrap_or_default();
        format!("exit {status:?}; stderr: {stderr}")
    }

    /// Opens `url` in a new page; returns the page's session.
    pub fn open(&mut self, url: &str) -> String {
        let target =
            self.call("Target.createTarget", json!({ "url": url }), None)["targetId"].clone();
        self.call(
            "Target.attachToTarget",
            json!({ "targetId": target, "flatten": true }),
            None,
        )["sessionId"]
            .as_str()
            .unwrap()
            .to_owned()
    }

    /// The page's DOM as it is now.
    pub fn dom(&mut self, session: &str) -> String {
        self.call(
            "Runtime.evaluate",
            json!({ "expression": "document.documentElement.outerHTML", "returnByValue": true }),
            Some(session),
        )["result"]["value"]
            .as_str()
            .unwrap_or_default()
            .to_owned()
    }

    /// Runs `script` in the page (a user's clicks, say).
    pub fn run(&mut self, session: &str, script: &str) {
        let r = self.call(
            "Runtime.evaluate",
            json!({ "expression": script, "returnByValue": true }),
            Some(session),
        );
        assert!(r.get("exceptionDetails").is_none(), "{script}: {r}");
    }

    /// Polls the page until `until` holds for its DOM, or `limit` passes; returns the last DOM.
    pub fn wait_for(
        &mut self,
        session: &str,
        limit: Duration,
        until: impl Fn(&str) -> bool,
    ) -> String {
        let t = std::time::Instant::now();
        loop {
            let dom = self.dom(session);
            if until(&dom) || t.elapsed() > limit {
                return dom;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
