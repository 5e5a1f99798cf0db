//! Where tract spends its time: per-node wall time of the optimised plan, one thread, batch 1.
//! `cargo run --release -p bench --example profile -- models/detector.onnx [runs] [plain|nhwc]`

use std::collections::HashMap;
use std::io::Write;
use std::time::Instant;

use anyhow::{Context, Result};
use tract_onnx::prelude::*;

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let path = args
        .get(1)
        .context("usage: profile MODEL.onnx [runs] [plain|nhwc]")?;
    let runs: usize = args.get(2).map_or(Ok(300), |s| s.parse())?;
    let nhwc = args.get(3).is_some_and(|s| s == "nhwc");
    let typed = tract_onnx::onnx()
        .model_for_path(path)?
        .with_input_fact(0, f32::fact([1, 1, 120, 160]).into())?
        .into_typed()?;
    let mut model = typed.into_decluttered()?;
    if nhwc {
        let t = tract_onnx::tract_core::transform::get_transform("conv_nhwc")?
            .context("no conv_nhwc")?;
        t.transform(&mut model)?;
        model.declutter()?;
    }
    let model = model.into_optimized()?;
    let plan = model.into_runnable()?;
    if std::env::var_os("PROFILE_INFO").is_some() {
        for node in plan.model().nodes() {
            let info = node.op().info().unwrap_or_default();
            if node.op().name().contains("MatMul") || node.op().name().contains("DepthWise") {
                let _ = writeln!(
                    std::io::stdout(),
                    "{} {}: {}",
                    node.op().name(),
                    node.name,
                    info.join(" | ")
                );
            }
        }
    }
    let mut state = plan.spawn()?;
    let input = Tensor::from_shape(&[1, 1, 120, 160], &vec![0.5f32; 19200])?;
    let mut per_node: HashMap<usize, (String, String, f64)> = HashMap::new();
    let mut total = 0.0;
    for i in 0..runs + 20 {
        let t0 = Instant::now();
        let record = i >= 20;
        state.run_plan_with_eval(
            tvec![input.clone().into_tvalue()],
            |ctx, st, node, inputs| {
                let t = Instant::now();
                let r = tract_onnx::tract_core::plan::eval(ctx, st, node, inputs);
                if record {
                    let e = per_node.entry(node.id).or_insert_with(|| {
                        (node.op().name().to_string(), node.name.to_string(), 0.0)
                    });
                    e.2 += t.elapsed().as_secs_f64();
                }
                r
            },
        )?;
        if record {
            total += t0.elapsed().as_secs_f64();
        }
    }
    let mut out = std::io::stdout().lock();
    let mut v: Vec<_> = per_node.into_values().collect();
    v.sort_by(|a, b| b.2.total_cmp(&a.2));
    let _ = writeln!(
        out,
        "{path}: mean {:.3} ms per run",
        total / runs as f64 * 1e3
    );
    let mut by_op: HashMap<String, f64> = HashMap::new();
    for (op, _, t) in &v {
        *by_op.entry(op.clone()).or_default() += t;
    }
    let mut ops: Vec<_> = by_op.into_iter().collect();
    ops.sort_by(|a, b| b.1.total_cmp(&a.1));
    for (op, t) in ops {
        let _ = writeln!(
            out,
            "  {:>6.1}%  {:.3} ms  {op}",
            t / total * 100.0,
            t / runs as f64 * 1e3
        );
    }
    let _ = writeln!(out, "  top nodes:");
    for (op, name, t) in v.iter().take(12) {
        let _ = writeln!(
            out,
            "  {:>6.1}%  {:.3} ms  {op}  {name}",
            t / total * 100.0,
            t / runs as f64 * 1e3
        );
    }
    Ok(())
}
