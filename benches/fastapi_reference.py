#!/usr/bin/env python3
"""The serving reference for `cptrl bench act`: FastAPI + uvicorn + onnxruntime serving one ONNX
policy with cptrl's `/v1` act body (`{"observations": {"encoding", "shape", "data"}, "mode"}`,
f32 or u8 base64), answering the greedy action, its probabilities and the value — what a Python
team would write first. Load it with the same generator, in the same run:

    pip install fastapi uvicorn onnxruntime numpy
    python3 benches/fastapi_reference.py models/stage1-cpu.onnx --port 8091 &
    cptrl bench act --addr 127.0.0.1:8091 --path /act --protocols v1-f32,v1-u8 \
        --policy models/stage1-cpu.onnx

One uvicorn worker, onnxruntime on two threads (the machine's cores), as the server under test.
"""
import argparse
import base64

import numpy as np
import onnxruntime as ort
import uvicorn
from fastapi import FastAPI, HTTPException
from pydantic import BaseModel

parser = argparse.ArgumentParser()
parser.add_argument("model")
parser.add_argument("--port", type=int, default=8091)
parser.add_argument("--threads", type=int, default=2)
args = parser.parse_args()

opts = ort.SessionOptions()
opts.intra_op_num_threads = args.threads
session = ort.InferenceSession(args.model, opts, providers=["CPUExecutionProvider"])
shape = session.get_inputs()[0].shape[1:]
app = FastAPI()


class Observations(BaseModel):
    encoding: str
    shape: list[int]
    data: str


class ActRequest(BaseModel):
    observations: Observations
    mode: str = "greedy"


@app.post("/act")
def act(req: ActRequest):
    raw = base64.b64decode(req.observations.data)
    if req.observations.encoding == "f32_base64":
        x = np.frombuffer(raw, dtype="<f4")
    elif req.observations.encoding == "u8_base64":
        x = np.frombuffer(raw, dtype=np.uint8).astype(np.float32) / np.float32(255.0)
    else:
        raise HTTPException(422, "encoding")
    x = x.reshape([-1, *shape])
    logits, value = session.run(["logits", "value"], {"obs": x})
    z = np.exp(logits - logits.max(axis=1, keepdims=True))
    p = z / z.sum(axis=1, keepdims=True)
    return {"actions": [{"action": int(np.argmax(p[k])), "probabilities": p[k].tolist(),
                         "value": float(value.reshape(-1)[k])} for k in range(len(p))]}


uvicorn.run(app, host="127.0.0.1", port=args.port, log_level="warning")
