//! Times the kernels on the shipped models' heaviest layers against the naive reference:
//! `cargo run --release -p conv-kernels --example layer_times`. (`bench --profile` times the
//! whole models in tract with and without these kernels; this is the per-layer view.)

use conv_kernels::{
    reference, Activation, Backend, DepthwiseConv, DepthwisePath, Geometry, PointwiseConv,
};
use std::time::Instant;

fn median_us(mut run: impl FnMut(), runs: usize) -> f64 {
    for _ in 0..20 {
        run();
    }
    let mut times: Vec<f64> = (0..runs)
        .map(|_| {
            let t = Instant::now();
            run();
            t.elapsed().as_secs_f64() * 1e6
        })
        .collect();
    times.sort_by(f64::total_cmp);
    times[runs / 10]
}

fn geometry(in_hw: (usize, usize), k: usize, s: usize, pad: usize) -> Geometry {
    let out = |n: usize| (n + 2 * pad - k) / s + 1;
    Geometry {
        in_h: in_hw.0,
        in_w: in_hw.1,
        out_h: out(in_hw.0),
        out_w: out(in_hw.1),
        kernel_h: k,
        kernel_w: k,
        stride_h: s,
        stride_w: s,
        pad_top: pad,
        pad_left: pad,
    }
}

fn main() {
    println!("| layer | backend | µs (10th percentile of 500) | GFLOP/s |");
    println!("|---|---|---|---|");
    let dw = [
        ("dw 3x3 64ch 30x40", 64, 1, geometry((30, 40), 3, 1, 1)),
        ("dw 3x3/2 16ch 60x80", 16, 1, geometry((60, 80), 3, 2, 1)),
        ("dw 3x3 256ch 8x10", 256, 1, geometry((8, 10), 3, 1, 1)),
        ("dw 3x3/2 64ch 30x40", 64, 1, geometry((30, 40), 3, 2, 1)),
        ("dw 3x3/2 256ch 8x10", 256, 1, geometry((8, 10), 3, 2, 1)),
        ("dw 3x3 128ch 15x20", 128, 1, geometry((15, 20), 3, 1, 1)),
        ("dw 3x3 256ch 4x5", 256, 1, geometry((4, 5), 3, 1, 1)),
        ("dw 5x5/2 12ch 60x80", 12, 1, geometry((60, 80), 5, 2, 2)),
        ("dw 5x5/2 48ch 30x40", 48, 1, geometry((30, 40), 5, 2, 2)),
        (
            "stem 3x3/2 1->16 120x160",
            1,
            16,
            geometry((120, 160), 3, 2, 1),
        ),
        (
            "conv 5x5/2 1->24 120x160 (PilotNet)",
            1,
            24,
            geometry((120, 160), 5, 2, 0),
        ),
    ];
    for (name, c, m, g) in dw {
        let w = vec![0.01; c * m * g.kernel_h * g.kernel_w];
        let input = vec![0.5; c * g.in_len()];
        let mut out = vec![0.0; c * m * g.out_len()];
        let picked = DepthwiseConv::new(g, c, m, w.clone(), vec![0.0; c * m], Activation::Relu)
            .expect("valid layer")
            .path();
        let paths = [
            DepthwisePath::Flattened,
            DepthwisePath::RowBlocked,
            DepthwisePath::ChannelBlocked,
        ];
        // Backends this CPU lacks are skipped (they would fall back to portable).
        let variants = paths
            .map(|p| (Backend::Avx512, Some(p)))
            .into_iter()
            .chain(paths.map(|p| (Backend::Avx2, Some(p))))
            .filter(|(backend, _)| Backend::runs(*backend))
            .chain(std::iter::once((Backend::Portable, None)));
        for (backend, path) in variants {
            let conv = DepthwiseConv::new(g, c, m, w.clone(), vec![0.0; c * m], Activation::Relu)
                .expect("valid layer")
                .with_backend(backend);
            let (conv, label) = match path {
                Some(p) => match conv.with_path(p) {
                    Ok(conv) => {
                        let mark = if p == picked { " (picked)" } else { "" };
                        (conv, format!("{backend:?} {p:?}{mark}"))
                    }
                    Err(_) => continue,
                },
                None => (conv, "Portable".to_string()),
            };
            let mut scratch = Vec::new();
            let us = median_us(
                || conv.run(&input, &mut out, &mut scratch).expect("run"),
                500,
            );
            let gflops = 2.0 * conv.macs() as f64 / us / 1e3;
            println!("| {name} | {label} | {us:.1} | {gflops:.1} |");
        }
        let us = median_us(
            || {
                std::hint::black_box(reference::depthwise(
                    &g,
                    c,
                    m,
                    &w,
                    &vec![0.0; c * m],
                    Activation::Relu,
                    &input,
                ));
            },
            20,
        );
        println!("| {name} | naive reference | {us:.1} | |");
    }
    let pw = [
        ("1x1 256->256 8x10", 256, 256, 80),
        ("1x1 128->128 15x20", 128, 128, 300),
        ("1x1 32->64 30x40", 32, 64, 1200),
        ("1x1 64->6 30x40", 64, 6, 1200),
        ("1x1 24->12 60x80", 24, 12, 4800),
        ("1x1 12->48 30x40", 12, 48, 1200),
        ("1x1 256->256 4x5", 256, 256, 20),
    ];
    for (name, i, o, p) in pw {
        let input = vec![0.5; i * p];
        let mut out = vec![0.0; o * p];
        let backends = [Backend::Avx512, Backend::Avx2, Backend::Portable];
        for backend in backends.into_iter().filter(|b| Backend::runs(*b)) {
            let conv =
                PointwiseConv::new(i, o, p, vec![0.01; i * o], vec![0.0; o], Activation::Relu)
                    .expect("valid layer")
                    .with_backend(backend);
            let us = median_us(|| conv.run(&input, &mut out).expect("run"), 500);
            let gflops = 2.0 * conv.macs() as f64 / us / 1e3;
            println!("| {name} | {:?} | {us:.1} | {gflops:.1} |", conv.backend());
        }
    }
}
