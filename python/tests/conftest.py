import json
import os
import pathlib
import subprocess

import pytest

REPO = pathlib.Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def cptrl_bin() -> str:
    """The `cptrl` binary the Python results are checked against (built by `cargo test`)."""
    path = os.environ.get("CPTRL_BIN", str(REPO / "target" / "debug" / "cptrl"))
    if not os.access(path, os.X_OK):
        pytest.fail(f"no cptrl binary at {path}: run `cargo build` or set CPTRL_BIN")
    return path


def run_json(*args, stdin=None):
    out = subprocess.run(args, input=stdin, capture_output=True, text=True, check=False)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)
