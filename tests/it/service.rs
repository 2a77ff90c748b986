//! A real service for integration tests: a fresh SQLite file, a models folder holding one tiny
//! policy, the server on a loopback port (port 0), and a minimal HTTP/1.1 client.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use cptrl::api::Server;
use cptrl::policy::build::HeadStyle;
use cptrl::service::{Service, ServiceConfig};

use crate::fixtures::{Naming, tiny_model};

pub const TOKEN: &str = "test-token";

/// A fresh folder under the target directory, unique to this test.
pub fn scratch(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!(
        "{name}-{}-{:?}",
        std::process::id(),
        std::thread::current().id()
    ));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("models")).unwrap();
    std::fs::write(
        dir.join("models").join("tiny.onnx"),
        tiny_model(21, Naming::Cptrl, HeadStyle::Gemm),
    )
    .unwrap();
    dir
}

pub struct App {
    pub addr: SocketAddr,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl App {
    /// Serves `dir/cptrl.db` and `dir/models` with the test token, once the models are imported.
    pub fn start(dir: &Path) -> App {
        Self::start_with(dir, |_| {})
    }

    /// As [`App::start`], with the config adjusted first.
    pub fn start_with(dir: &Path, adjust: impl FnOnce(&mut ServiceConfig)) -> App {
        let mut cfg = ServiceConfig {
            db: cptrl::store::Location::Sqlite(dir.join("cptrl.db")),
            models_dir: dir.join("models"),
            workers: 1,
            token: Some(TOKEN.into()),
            engine: Default::default(),
            seed: 0,
            chunk_episodes: 16,
            lease: Default::default(),
            poll: Duration::from_millis(100),
            registry_bytes: cptrl::jobs::library::DEFAULT_REGISTRY_BYTES,
            batch: Default::default(),
            allowed_hosts: vec![],
        };
        adjust(&mut cfg);
        let (addr_tx, addr_rx) = std::sync::mpsc::channel();
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let thread = std::thread::spawn(move || {
            let rt = tokio::runtime::Runtime::new().unwrap();
            rt.block_on(async move {
                let mut service = Service::start(cfg).await.unwrap();
                service.ready().await;
                let server =
                    Server::bind("127.0.0.1:0".parse().unwrap(), Arc::clone(&service.state))
                        .await
                        .unwrap();
                addr_tx.send(server.local_addr).unwrap();
                server
                    .run_until_stopped(async {
                        let _ = stop_rx.await;
                    })
                    .await
                    .unwrap();
                service.shutdown().await;
            });
        });
        App {
            addr: addr_rx.recv().unwrap(),
            stop: Some(stop_tx),
            thread: Some(thread),
        }
    }

    /// Graceful shutdown: running jobs checkpoint and return to the queue.
    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        if let Some(t) = self.thread.take() {
            t.join().unwrap();
        }
    }

    pub fn get(&self, path: &str) -> Reply {
        request(self.addr, "GET", path, &[], b"")
    }

    /// A JSON request with the bearer token.
    pub fn send(&self, method: &str, path: &str, body: &serde_json::Value) -> Reply {
        let auth = format!("Bearer {TOKEN}");
        request(
            self.addr,
            method,
            path,
            &[
                ("Authorization", &auth),
                ("Content-Type", "application/json"),
            ],
            body.to_string().as_bytes(),
        )
    }

    /// Polls a job until it is finished (or fails the test after `limit`).
    pub fn wait_job(&self, id: i64, limit: Duration) -> serde_json::Value {
        let t = Instant::now();
        loop {
            let j = self.get(&format!("/v1/jobs/{id}")).json();
            let status = j["status"].as_str().unwrap().to_owned();
            if ["succeeded", "failed", "cancelled"].contains(&status.as_str()) {
                return j;
            }
            assert!(
                t.elapsed() < limit,
                "job {id} still {status} after {limit:?}: {j}"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for App {
    fn drop(&mut self) {
        self.shutdown();
    }
}

pub struct Reply {
    pub status: u16,
    pub headers: Vec<(String, String)>,
    pub body: Vec<u8>,
}

impl Reply {
    pub fn json(&self) -> serde_json::Value {
        serde_json::from_slice(&self.body)
            .unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&self.body)))
    }

    pub fn text(&self) -> String {
        String::from_utf8_lossy(&self.body).into_owned()
    }

    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(k, _)| k.eq_ignore_ascii_case(name))
            .map(|(_, v)| v.as_str())
    }
}

/// One HTTP/1.1 request with `Connection: close`; a chunked body is decoded.
pub fn request(
    addr: SocketAddr,
    method: &str,
    path: &str,
    headers: &[(&str, &str)],
    body: &[u8],
) -> Reply {
    let mut s = TcpStream::connect(addr).unwrap();
    let mut head = format!(
        "{method} {path} HTTP/1.1\r\nConnection: close\r\nContent-Length: {}\r\n",
        body.len()
    );
    // The address as the Host, unless the test sends its own.
    if !headers.iter().any(|(k, _)| k.eq_ignore_ascii_case("host")) {
        head.push_str(&format!("Host: {addr}\r\n"));
    }
    for (k, v) in headers {
        head.push_str(&format!("{k}: {v}\r\n"));
    }
    head.push_str("\r\n");
    s.write_all(head.as_bytes()).unwrap();
    s.write_all(body).unwrap();
    let mut raw = Vec::new();
    s.read_to_end(&mut raw).unwrap();
    let split = raw.windows(4).position(|w| w == b"\r\n\r\n").unwrap();
    let head = String::from_utf8_lossy(&raw[..split]).into_owned();
    let mut body = raw[split + 4..].to_vec();
    let mut lines = head.lines();
    let status = lines
        .next()
        .unwrap()
        .split(' ')
        .nth(1)
        .unwrap()
        .parse()
        .unwrap();
    let headers: Vec<(String, String)> = lines
        .filter_map(|l| l.split_once(": "))
        .map(|(k, v)| (k.to_owned(), v.to_owned()))
        .collect();
    if headers
        .iter()
        .any(|(k, v)| k.eq_ignore_ascii_case("transfer-encoding") && v.contains("chunked"))
    {
        body = dechunk(&body);
    }
    Reply {
        status,
        headers,
        body,
    }
}

fn dechunk(mut raw: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    while let Some(eol) = raw.windows(2).position(|w| w == b"\r\n") {
        let size = usize::from_str_radix(String::from_utf8_lossy(&raw[..eol]).trim(), 16).unwrap();
        if size == 0 {
            break;
        }
        out.extend_from_slice(&raw[eol + 2..eol + 2 + size]);
        raw = &raw[eol + 2 + size + 2..];
    }
    out
}
