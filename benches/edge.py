"""What one anonymous caller can make `cptrl serve` spend, for one or more builds in the same run.

    python3 benches/edge.py target/debug/cptrl [reference/cptrl ...]

For each binary: a fresh server on a loopback port (its own database, the shipped Stage 1 model),
then
  1. the report's act body: 64 MiB of nested JSON (`{"observations": [0,0,0,...]}`) — the
     server's peak RSS growth (VmHWM) and the time to its answer;
  2. `/livez` while 8 concurrent worst-case `/v1/risk` requests (100,000 samples × 200
     bootstrap resamples) run — p50/p99 against the same server idle.
Numbers are printed per binary, so a build is compared with a reference on the same machine in
the same run. Bounded: 8 heavy requests, probes every 10 ms until they finish, 120 s at most.
"""
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request

MODEL = os.path.join(os.path.dirname(__file__), "..", "models", "stage1-cpu.onnx")


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def peak_rss_kb(pid):
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    raise RuntimeError("no VmHWM")


def post(url, body, ctype="application/json", timeout=300):
    req = urllib.request.Request(url, data=body, method="POST")
    req.add_header("Content-Type", ctype)
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status
    except urllib.error.HTTPError as e:
        return e.code
    except (ConnectionError, urllib.error.URLError):
        return 0


def post_raw(port, path, body):
    """POSTs `body` while reading the answer (a server may answer before reading it all);
    returns the status (0 if none came)."""
    s = socket.create_connection(("127.0.0.1", port), timeout=300)
    head = (f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nConnection: close\r\n"
            f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n\r\n").encode()

    def send():
        try:
            s.sendall(head + body)
        except OSError:
            pass

    writer = threading.Thread(target=send)
    writer.start()
    raw = b""
    try:
        while b"\r\n" not in raw:
            chunk = s.recv(4096)
            if not chunk:
                break
            raw += chunk
    except OSError:
        pass
    s.close()
    writer.join()
    try:
        return int(raw.split(b" ")[1])
    except (IndexError, ValueError):
        return 0


def get_ms(url):
    t = time.perf_counter()
    with urllib.request.urlopen(url, timeout=60) as r:
        r.read()
    return (time.perf_counter() - t) * 1e3


def pct(xs, p):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(len(xs) * p))]


def measure(binary):
    work = tempfile.mkdtemp()
    os.mkdir(os.path.join(work, "models"))
    shutil.copy(MODEL, os.path.join(work, "models"))
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    server = subprocess.Popen(
        [binary, "serve", "--addr", f"127.0.0.1:{port}", "--workers", "1",
         "--db", os.path.join(work, "cptrl.db"), "--models", os.path.join(work, "models")],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        for _ in range(600):
            try:
                urllib.request.urlopen(base + "/readyz", timeout=1)
                break
            except Exception:
                time.sleep(0.1)
        policy = json.load(urllib.request.urlopen(base + "/v1/policies"))["items"][0]["id"]
        before = peak_rss_kb(server.pid)
        body = b'{"observations": [' + b"0," * ((64 << 20) // 2 - 16) + b"0]}"
        t = time.perf_counter()
        status = post_raw(port, f"/v1/policies/{policy}/act", body)
        act_s = time.perf_counter() - t
        grown = peak_rss_kb(server.pid) - before

        idle = [get_ms(base + "/livez") for _ in range(200)]
        samples = [((k * 7919) % 1000) / 1000 for k in range(100_000)]
        risk = json.dumps({"samples": samples, "bootstrap": {"resamples": 200}}).encode()
        heavy = [threading.Thread(target=post, args=(base + "/v1/risk", risk)) for _ in range(8)]
        for h in heavy:
            h.start()
        loaded, t0 = [], time.time()
        while any(h.is_alive() for h in heavy) and time.time() - t0 < 120:
            loaded.append(get_ms(base + "/livez"))
            time.sleep(0.01)
        for h in heavy:
            h.join()
        return {
            "binary": binary,
            "act_64MiB": {"status": status, "seconds": round(act_s, 3), "peak_rss_growth_MB": round(grown / 1024, 1)},
            "livez_ms": {
                "idle": {"p50": round(pct(idle, 0.5), 2), "p99": round(pct(idle, 0.99), 2)},
                "under_8_risk": {"probes": len(loaded), "p50": round(pct(loaded, 0.5), 2),
                                 "p99": round(pct(loaded, 0.99), 2), "max": round(max(loaded), 2)},
            },
        }
    finally:
        server.terminate()
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    for b in sys.argv[1:]:
        print(json.dumps(measure(b)), flush=True)
