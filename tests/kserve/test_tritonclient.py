"""The Open Inference Protocol (`/v2`) against clients written by someone else: Triton's
`tritonclient.http` (and KServe's `InferenceRESTClient` where the `kserve` package is installed),
on a live `cptrl serve` with the shipped models.

Numbers are checked against two independent truths: `/v1` act on the same observations (the
same dynamic batches and head: equal to 1e-5) and onnxruntime running the ONNX file itself
(another engine: 1e-4).

    CPTRL_BIN=target/debug/cptrl python3 -m pytest tests/kserve -q
"""
import base64
import hashlib
import json
import os
import pathlib
import sys
import urllib.request

import numpy as np
import pytest
import tritonclient.http as httpclient
from tritonclient.utils import InferenceServerException

REPO = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests" / "pylib"))  # not tests/: tests/kserve would shadow kserve
from live_server import serve  # noqa: E402
TOKEN = "kserve-test"
STAGE1 = REPO / "models" / "stage1-cpu.onnx"
CPT = REPO / "models" / "stage2-cpu-CPT.onnx"


def sha256(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    try:
        with serve(tmp_path_factory.mktemp("kserve"), [STAGE1, CPT], TOKEN, workers=0) as (base, url):
            yield {"base": base, "url": url}
    except RuntimeError as e:
        pytest.fail(str(e))


@pytest.fixture(scope="module")
def client(server):
    return httpclient.InferenceServerClient(url=server["url"])


def v1(server, method, path, body=None):
    req = urllib.request.Request(server["base"] + path, method=method,
                                 data=None if body is None else json.dumps(body).encode())
    req.add_header("Content-Type", "application/json")
    req.add_header("Authorization", f"Bearer {TOKEN}")
    with urllib.request.urlopen(req, timeout=120) as r:
        raw = r.read()
        return json.loads(raw) if raw else None


def observations(n, seed):
    """`n` observations of the shipped models' shape as pixels: uint8 and their float form."""
    pixels = np.random.default_rng(seed).integers(0, 256, size=(n, 4, 64, 64), dtype=np.uint8)
    return pixels, pixels.astype(np.float32) / np.float32(255.0)


def softmax(logits):
    z = np.exp(logits - logits.max(axis=1, keepdims=True))
    return z / z.sum(axis=1, keepdims=True)


def act(server, model, pixels):
    """`/v1` act on the same observations (u8_base64, the same 1/255 scaling)."""
    body = {"observations": {"encoding": "u8_base64", "shape": list(pixels.shape),
                             "data": base64.b64encode(pixels.tobytes()).decode()},
            "mode": "greedy"}
    out = v1(server, "POST", f"/v1/policies/{model}/act", body)["actions"]
    return (np.array([a["probabilities"] for a in out], dtype=np.float64),
            np.array([a["value"] for a in out], dtype=np.float64))


def infer(client, model, data, datatype, binary, version=""):
    inp = httpclient.InferInput("obs", list(data.shape), datatype)
    inp.set_data_from_numpy(data, binary_data=binary)
    outputs = [httpclient.InferRequestedOutput(n, binary_data=binary)
               for n in ("logits", "value", "features")]
    return client.infer(model, [inp], model_version=version, outputs=outputs,
                        request_id=f"req-{datatype}-{binary}")


def test_server_health_and_metadata(client):
    assert client.is_server_live()
    assert client.is_server_ready()
    meta = client.get_server_metadata()
    assert meta["name"] == "cptrl"
    assert "binary_tensor_data" in meta["extensions"]


def test_model_metadata_states_the_contract(client):
    model = sha256(STAGE1)
    assert client.is_model_ready(model)
    meta = client.get_model_metadata(model)
    assert meta["platform"] == "onnx"
    assert meta["inputs"] == [{"name": "obs", "datatype": "FP32", "shape": [-1, 4, 64, 64]}]
    outputs = {o["name"]: o["shape"] for o in meta["outputs"]}
    assert outputs == {"logits": [-1, 33], "value": [-1, 1], "features": [-1, 256]}
    assert not client.is_model_ready("no-such-model")
    with pytest.raises(InferenceServerException) as e:
        client.get_model_metadata("no-such-model")
    assert e.value.status() == "404"


@pytest.mark.parametrize("n", [1, 64])
@pytest.mark.parametrize("binary", [True, False])
@pytest.mark.parametrize("datatype", ["FP32", "UINT8"])
def test_infer_equals_v1_act_and_onnxruntime(server, client, n, binary, datatype):
    import onnxruntime as ort

    model = sha256(STAGE1)
    pixels, floats = observations(n, seed=n + binary)
    sent = floats if datatype == "FP32" else pixels
    result = infer(client, model, sent, datatype, binary)
    assert result.get_response()["id"] == f"req-{datatype}-{binary}"
    assert result.get_response()["model_version"] == model
    logits = result.as_numpy("logits")
    value = result.as_numpy("value")
    features = result.as_numpy("features")
    assert logits.shape == (n, 33) and logits.dtype == np.float32
    assert value.shape == (n, 1) and features.shape == (n, 256)

    probabilities, v1_value = act(server, model, pixels)
    np.testing.assert_allclose(softmax(logits.astype(np.float64)), probabilities, atol=1e-5, rtol=0)
    np.testing.assert_allclose(value[:, 0], v1_value, atol=1e-5, rtol=0)

    session = ort.InferenceSession(str(STAGE1), providers=["CPUExecutionProvider"])
    ref = dict(zip([o.name for o in session.get_outputs()], session.run(None, {"obs": floats})))
    np.testing.assert_allclose(logits, ref["logits"], atol=1e-4, rtol=0)
    np.testing.assert_allclose(value.reshape(-1), ref["value"].reshape(-1), atol=1e-4, rtol=0)
    np.testing.assert_allclose(features, ref["features"], atol=1e-4, rtol=0)


def test_model_config_is_tritons_model_configuration(client):
    assert "model_configuration" in client.get_server_metadata()["extensions"]
    model = sha256(STAGE1)
    config = client.get_model_config(model)
    assert config["name"] == model and config["platform"] == "onnxruntime_onnx"
    assert config["max_batch_size"] == 256, "the most observations one infer takes"
    # With a positive max_batch_size, dims leave the batch dimension out.
    assert config["input"] == [{"name": "obs", "data_type": "TYPE_FP32", "dims": [4, 64, 64]}]
    dims = {o["name"]: o["dims"] for o in config["output"]}
    assert dims == {"logits": [33], "value": [1], "features": [256]}
    assert client.get_model_config(model, model_version=model)["input"] == config["input"]
    with pytest.raises(InferenceServerException) as e:
        client.get_model_config("no-such-model")
    assert e.value.status() == "404"


def test_requested_outputs_only_are_sent(client):
    model = sha256(STAGE1)
    _, floats = observations(3, seed=7)
    inp = httpclient.InferInput("obs", [3, 4, 64, 64], "FP32")
    inp.set_data_from_numpy(floats, binary_data=True)
    result = client.infer(model, [inp], outputs=[httpclient.InferRequestedOutput("value")])
    assert result.as_numpy("value").shape == (3, 1)
    assert result.as_numpy("logits") is None and result.as_numpy("features") is None
    # No outputs named: all three, as binary data (the client asks so).
    result = client.infer(model, [inp])
    assert {o["name"] for o in result.get_response()["outputs"]} == {"logits", "value", "features"}
    assert all("binary_data_size" in o["parameters"] for o in result.get_response()["outputs"])


def test_versions_are_the_lineage_and_pin_a_policy(server, client):
    parent, child = sha256(STAGE1), sha256(CPT)
    v1(server, "PUT", "/v1/aliases/kserve-safe", {"policy": child})
    meta = client.get_model_metadata("kserve-safe")
    assert meta["versions"] == [child, parent], "the alias's policy, then its Stage 1 parent"
    _, floats = observations(2, seed=3)
    by_alias = infer(client, "kserve-safe", floats, "FP32", True)
    pinned_parent = infer(client, "kserve-safe", floats, "FP32", True, version=parent)
    direct_parent = infer(client, parent, floats, "FP32", True)
    assert by_alias.get_response()["model_version"] == child
    assert pinned_parent.get_response()["model_version"] == parent
    np.testing.assert_array_equal(pinned_parent.as_numpy("logits"), direct_parent.as_numpy("logits"))
    assert not np.array_equal(by_alias.as_numpy("logits"), direct_parent.as_numpy("logits"))
    assert client.is_model_ready("kserve-safe", model_version=parent)
    with pytest.raises(InferenceServerException) as e:
        infer(client, "kserve-safe", floats, "FP32", True, version="0" * 64)
    assert e.value.status() == "404"
    assert "lineage" in e.value.message()
    index = client.get_model_repository_index()
    names = {(m["name"], m.get("version")) for m in index}
    assert (parent, parent) in names and (child, child) in names
    assert ("kserve-safe", child) in names


def test_bad_requests_get_the_protocols_errors(client):
    model = sha256(STAGE1)
    inp = httpclient.InferInput("obs", [1, 4, 32, 32], "FP32")
    inp.set_data_from_numpy(np.zeros((1, 4, 32, 32), np.float32), binary_data=True)
    with pytest.raises(InferenceServerException) as e:
        client.infer(model, [inp])
    assert e.value.status() == "400"
    assert "inputs[0].shape" in e.value.message() and "[N, 4, 64, 64]" in e.value.message()
    inp = httpclient.InferInput("obs", [1, 4, 64, 64], "FP32")
    inp.set_data_from_numpy(np.full((1, 4, 64, 64), 2.0, np.float32), binary_data=False)
    with pytest.raises(InferenceServerException) as e:
        client.infer(model, [inp])
    assert e.value.status() == "400" and "outside [0, 1]" in e.value.message()
    inp = httpclient.InferInput("obs", [1, 4, 64, 64], "INT32")
    inp.set_data_from_numpy(np.zeros((1, 4, 64, 64), np.int32), binary_data=True)
    with pytest.raises(InferenceServerException) as e:
        client.infer(model, [inp])
    assert e.value.status() == "400" and "inputs[0].datatype" in e.value.message()


def test_statistics_count_what_ran(client):
    model = sha256(STAGE1)
    before = client.get_inference_statistics(model)["model_stats"][0]
    _, floats = observations(5, seed=11)
    infer(client, model, floats, "FP32", True)
    after = client.get_inference_statistics(model)["model_stats"][0]
    assert after["inference_count"] - before["inference_count"] == 5
    assert after["execution_count"] - before["execution_count"] == 1
    assert after["inference_stats"]["success"]["count"] == before["inference_stats"]["success"]["count"] + 1
    assert after["last_inference"] >= before["last_inference"]


def test_kserve_sdk_client_agrees(server):
    """KServe's own REST client, where the `kserve` package is installed (it is optional: the
    SDK pulls in a Kubernetes client; CI installs it and sets CPTRL_REQUIRE_KSERVE)."""
    if os.environ.get("CPTRL_REQUIRE_KSERVE"):
        import kserve
    else:
        kserve = pytest.importorskip("kserve")
    import asyncio

    model = sha256(STAGE1)
    _, floats = observations(2, seed=5)

    async def run():
        client = kserve.InferenceRESTClient(kserve.RESTConfig(protocol="v2"))
        try:
            req = kserve.InferRequest(model_name=model, infer_inputs=[
                kserve.InferInput("obs", list(floats.shape), "FP32", data=floats.reshape(-1).tolist())])
            return await client.infer(server["base"], req, model_name=model)
        finally:
            await client.close()

    res = asyncio.run(run())
    logits = np.array(res.outputs[[o.name for o in res.outputs].index("logits")].data,
                      dtype=np.float32).reshape(2, 33)
    ref = infer(httpclient.InferenceServerClient(url=server["url"]), model, floats, "FP32", False)
    np.testing.assert_array_equal(logits, ref.as_numpy("logits"))
