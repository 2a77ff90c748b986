"""A live `cptrl serve` for the Python tests (tests/kserve, tests/first_hour): the binary from
`CPTRL_BIN` (or target/debug), on a free port, its own database and models folder."""
import contextlib
import os
import pathlib
import shutil
import socket
import subprocess
import time
import urllib.error
import urllib.request

REPO = pathlib.Path(__file__).resolve().parents[2]


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def serve(work, models, token, workers):
    """Serves copies of `models` (paths, no evaluations.json: nothing is queued) from `work`
    with `workers` job workers; yields `(base_url, host_port)` once /readyz answers."""
    binary = os.environ.get("CPTRL_BIN", str(REPO / "target" / "debug" / "cptrl"))
    if not os.access(binary, os.X_OK):
        raise RuntimeError(f"no cptrl binary at {binary}: run `cargo build` or set CPTRL_BIN")
    folder = work / "models"
    folder.mkdir()
    for m in models:
        shutil.copy(m, folder)
    port = free_port()
    log = work / "serve.log"
    proc = subprocess.Popen(
        [binary, "serve", "--addr", f"127.0.0.1:{port}", "--db", str(work / "cptrl.db"),
         "--models", str(folder), "--workers", str(workers)],
        env={**os.environ, "CPTRL_TOKEN": token},
        stdout=subprocess.DEVNULL, stderr=open(log, "w"))
    base = f"http://127.0.0.1:{port}"
    deadline = time.time() + 120
    while True:
        try:
            urllib.request.urlopen(base + "/readyz", timeout=5)
            break
        except (urllib.error.URLError, ConnectionError):
            if time.time() > deadline or proc.poll() is not None:
                proc.kill()
                raise RuntimeError("cptrl serve did not become ready: " + log.read_text())
            time.sleep(0.3)
    try:
        yield base, f"127.0.0.1:{port}"
    finally:
        proc.terminate()
        proc.wait(timeout=30)
