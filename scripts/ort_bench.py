#!/usr/bin/env python3
"""Times an ONNX forecaster with onnxruntime, for `occ bench forecast --model M.onnx`.

Usage: ort_bench.py MODEL --threads N --iters N
Prints one JSON object: {"ort_ms_p50": ..., "ort_version": ...}. The input is the same
synthetic pattern as occ_forecaster::bench (about 5 % of the voxels set).
"""
import argparse
import json
import statistics
import time

import numpy as np
import onnxruntime as ort


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("model")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--iters", type=int, default=20)
    a = p.parse_args()
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = a.threads
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    sess = ort.InferenceSession(a.model, opts, providers=["CPUExecutionProvider"])
    inp = sess.get_inputs()[0]
    shape = [d if isinstance(d, int) else 1 for d in inp.shape]
    n = int(np.prod(shape))
    i = np.arange(n, dtype=np.uint64)
    pattern = (((i * np.uint64(2654435761)) & np.uint64(0xFFFFFFFF)) >> np.uint64(7)) % np.uint64(20) == 0
    dtype = np.uint8 if "uint8" in inp.type else np.float32
    x = pattern.astype(dtype).reshape(shape)
    sess.run(None, {inp.name: x})
    times = []
    for _ in range(max(1, a.iters)):
        t0 = time.perf_counter()
        sess.run(None, {inp.name: x})
        times.append((time.perf_counter() - t0) * 1e3)
    print(json.dumps({"ort_ms_p50": statistics.median(times), "ort_version": ort.__version__}))


if __name__ == "__main__":
    main()
