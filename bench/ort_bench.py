"""onnxruntime reference timing for the Table III bench (run by `bench`, not by hand).

One thread (intra_op_num_threads=1, inter_op_num_threads=1, sequential execution, all graph
optimisations), the same input the Rust side fed tract (a raw little-endian f32 file), the same
warm-up and iteration count. Prints one JSON line: {"p50_us", "p99_us", "mean_us", "n", "outputs"}.
"""

import argparse
import json
import time

import numpy as np
import onnxruntime as ort


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--model", required=True)
    ap.add_argument("--input", required=True, help="raw f32 file (NCHW)")
    ap.add_argument("--shape", required=True, help="comma-separated input shape, e.g. 1,1,120,160")
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--iterations", type=int, default=200)
    args = ap.parse_args()

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    sess = ort.InferenceSession(args.model, opts, providers=["CPUExecutionProvider"])
    shape = [int(d) for d in args.shape.split(",")]
    x = np.fromfile(args.input, dtype="<f4").reshape(shape)
    name = sess.get_inputs()[0].name
    feed = {name: x}
    for _ in range(args.warmup):
        sess.run(None, feed)
    times = []
    outputs = None
    for _ in range(args.iterations):
        t = time.perf_counter_ns()
        outputs = sess.run(None, feed)
        times.append((time.perf_counter_ns() - t) / 1e3)
    times.sort()

    def pct(p: float) -> float:
        return times[round((len(times) - 1) * p)]

    first = [float(v) for v in np.asarray(outputs[0]).ravel()[:8]] if outputs else []
    print(json.dumps({
        "p50_us": pct(0.5),
        "p99_us": pct(0.99),
        "mean_us": sum(times) / len(times),
        "n": len(times),
        "ort_version": ort.__version__,
        "first_outputs": first,
        "output_names": [o.name for o in sess.get_outputs()],
    }))


if __name__ == "__main__":
    main()
