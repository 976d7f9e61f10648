"""onnxruntime side of `vgloc bench extract --compare-onnxruntime`.

Runs the same ONNX file on the same input tensor (a 2-D float32 .npy, one row per image,
reshaped to --shape B,3,H,W) with --threads intra-op threads, one inter-op thread and
sequential execution, and the same timing loop as the Rust side: session creation (load_s),
one untimed run (warmup_s), then runs until --min-time seconds have passed (at least one).
Writes the output tensor as a 2-D float32 .npy (one row per image) to --output so that the
caller can compare it with its own, and prints one JSON line on stdout.

Run inside the bench venv:  python3 -m venv .venv-bench && .venv-bench/bin/pip install onnxruntime numpy
"""

import argparse
import json
import sys
import time

try:
    import numpy as np
    import onnxruntime as ort
except ImportError as e:
    print(f"ort_bench.py: {e}; install with: python3 -m venv .venv-bench && "
          ".venv-bench/bin/pip install onnxruntime numpy", file=sys.stderr)
    sys.exit(3)


def main():
    ap = argparse.ArgumentParser()
    for a in ["--model", "--input", "--shape", "--output"]:
        ap.add_argument(a, required=True)
    ap.add_argument("--threads", type=int, required=True)
    ap.add_argument("--min-time", type=float, default=2.0)
    args = ap.parse_args()
    shape = [int(d) for d in args.shape.split(",")]
    x = np.ascontiguousarray(np.load(args.input), dtype=np.float32).reshape(shape)

    so = ort.SessionOptions()
    so.intra_op_num_threads = args.threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    t0 = time.perf_counter()
    sess = ort.InferenceSession(args.model, so, providers=["CPUExecutionProvider"])
    load_s = time.perf_counter() - t0
    feed = {sess.get_inputs()[0].name: x}
    first_output = sess.get_outputs()[0].name

    t0 = time.perf_counter()
    y = sess.run([first_output], feed)[0]
    warmup_s = time.perf_counter() - t0

    secs, start = [], time.perf_counter()
    while True:
        t0 = time.perf_counter()
        sess.run([first_output], feed)
        secs.append(time.perf_counter() - t0)
        if time.perf_counter() - start >= args.min_time:
            break

    y = np.ascontiguousarray(y, dtype=np.float32)
    np.save(args.output, y.reshape(y.shape[0], -1))
    print(json.dumps({
        "version": f"onnxruntime {ort.__version__}",
        "load_s": load_s,
        "warmup_s": warmup_s,
        "seconds": secs,
        "output_shape": list(y.shape),
    }), flush=True)


if __name__ == "__main__":
    main()
