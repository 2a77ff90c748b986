#!/usr/bin/env python3
"""The reference for `cptrl bench engine` and benches/policy.rs: PyPI onnxruntime on the same ONNX
file, two intra-op threads, one JSON line per batch size. The observation shape is the model's
own input. `pip install onnxruntime numpy`, then
`python3 benches/onnxruntime_reference.py FILE [--batch 1,64] [--seconds 3]`."""
import argparse
import json
import time

import numpy as np
import onnxruntime as ort

ap = argparse.ArgumentParser()
ap.add_argument("model")
ap.add_argument("--batch", default="1,64")
ap.add_argument("--seconds", type=float, default=3.0)
ap.add_argument("--threads", type=int, default=2)
args = ap.parse_args()

opts = ort.SessionOptions()
opts.intra_op_num_threads = args.threads
sess = ort.InferenceSession(args.model, opts, providers=["CPUExecutionProvider"])
chw = [int(d) for d in sess.get_inputs()[0].shape[1:]]
for batch in (int(b) for b in args.batch.split(",")):
    x = np.random.default_rng(0).random((batch, *chw), dtype=np.float32)
    sess.run(None, {"obs": x})
    n, t = 0, time.perf_counter()
    while time.perf_counter() - t < args.seconds:
        sess.run(None, {"obs": x})
        n += batch
    dt = time.perf_counter() - t
    print(json.dumps({"engine": "onnxruntime-python", "version": ort.__version__, "batch": batch,
                      "samples_per_s": n / dt, "ms_per_call": 1e3 * dt / (n / batch)}), flush=True)
