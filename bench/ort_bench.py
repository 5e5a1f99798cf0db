"""onnxruntime reference timing for the Table III bench (run by `bench`, not by hand).

One thread (intra_op_num_threads=1, inter_op_num_threads=1, sequential execution, all graph
optimisations), the same input the Rust side fed tract (a raw little-endian f32 file), the same
warm-up and iteration count. Prints one JSON line: {"p50_us", "p99_us", "mean_us", "n", "outputs"}.

With --profile PREFIX (used by `bench --profile`), after the timing above it also runs a second
session with onnxruntime's own profiler (SessionOptions.enable_profiling, same options, same
input, same warm-up and iterations) and adds "profile" to the JSON line: per node of the
optimised graph (name, op type after fusion, provider, shapes) the kernel time summed over the
timed runs, plus the runs' own "model_run" time. The trace is left at PREFIX*.json.
"""

import argparse
import json
import os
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
    ap.add_argument("--profile", help="also profile per node; trace file prefix")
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
    profile = profile_nodes(args, feed) if args.profile else None

    def pct(p: float) -> float:
        return times[round((len(times) - 1) * p)]

    first = [float(v) for v in np.asarray(outputs[0]).ravel()[:8]] if outputs else []
    result = {
        "p50_us": pct(0.5),
        "p99_us": pct(0.99),
        "mean_us": sum(times) / len(times),
        "n": len(times),
        "ort_version": ort.__version__,
        "first_outputs": first,
        "output_names": [o.name for o in sess.get_outputs()],
    }
    if profile is not None:
        result["profile"] = profile
    print(json.dumps(result))


def profile_nodes(args, feed) -> dict:
    """Per-node kernel times from onnxruntime's profiler over the timed runs (warm-up excluded)."""
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.enable_profiling = True
    opts.profile_file_prefix = args.profile
    sess = ort.InferenceSession(args.model, opts, providers=["CPUExecutionProvider"])
    for _ in range(args.warmup + args.iterations):
        sess.run(None, feed)
    path = sess.end_profiling()
    with open(path) as f:
        events = json.load(f)
    runs = [e for e in events if e.get("cat") == "Session" and e.get("name") == "model_run"]
    timed = runs[-args.iterations:]
    spans = [(e["ts"], e["ts"] + e["dur"]) for e in timed]
    start = spans[0][0] if spans else 0
    nodes: dict = {}
    for e in events:
        if e.get("cat") != "Node" or not e.get("name", "").endswith("_kernel_time"):
            continue
        if e["ts"] < start:
            continue
        a = e.get("args", {})
        name = e["name"][: -len("_kernel_time")]
        n = nodes.setdefault(name, {
            "name": name,
            "op": a.get("op_name", "?"),
            "provider": a.get("provider", "?"),
            "input_shapes": a.get("input_type_shape", []),
            "output_shapes": a.get("output_type_shape", []),
            "total_us": 0.0,
            "calls": 0,
        })
        n["total_us"] += float(e["dur"])
        n["calls"] += 1
    return {
        "runs": len(timed),
        "model_run_total_us": float(sum(e["dur"] for e in timed)),
        "trace": os.path.abspath(path),
        "nodes": list(nodes.values()),
    }


if __name__ == "__main__":
    main()
