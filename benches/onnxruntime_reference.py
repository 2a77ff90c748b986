#!/usr/bin/env python3
"""The reference for benches/policy.rs: PyPI onnxruntime on the same ONNX file, at batch 1 and 64,
two threads. Make the file with `CPTRL_BENCH_WRITE_MODEL=/tmp/paper.onnx cargo bench --bench policy`
(or `cptrl policy random --out /tmp/paper.onnx`), then `pip install onnxruntime numpy` and run
`python3 benches/onnxruntime_reference.py /tmp/paper.onnx`."""
import sys
import time

import numpy as np
import onnxruntime as ort

opts = ort.SessionOptions()
opts.intra_op_num_threads = 2
sess = ort.InferenceSession(sys.argv[1], opts, providers=["CPUExecutionProvider"])
for batch in (1, 64):
    x = np.full((batch, 4, 126, 126), 0.5, dtype=np.float32)
    sess.run(None, {"obs": x})
    n, t = 0, time.perf_counter()
    while time.perf_counter() - t < 3.0:
        sess.run(None, {"obs": x})
        n += batch
    dt = time.perf_counter() - t
    print(f"onnxruntime batch {batch}: {n / dt:.0f} samples/s, {1e3 * dt / (n / batch):.3f} ms per call")
