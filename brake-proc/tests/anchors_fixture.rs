//! The anchors rebuilt from the shipped detector's `dualdrive.anchors` metadata equal the ones
//! torchvision produced (models/fixtures/detector.anchors.f32: [A, 4] cx, cy, w, h normalised).

use std::path::Path;

#[test]
fn anchors_match_torchvision() {
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
    let file =
        inference::ModelFile::read(models.join("detector.onnx")).unwrap_or_else(|e| panic!("{e}"));
    let spec = file
        .metadata()
        .detection()
        .expect("detection metadata")
        .anchors;
    let anchors = brake_proc::generate_anchors(&spec);
    let reference =
        inference::read_f32_file(models.join("fixtures/detector.anchors.f32")).expect("fixture");
    assert_eq!(anchors.len() * 4, reference.len(), "anchor count");
    let mut worst = 0.0f32;
    for (i, (a, r)) in anchors.iter().zip(reference.chunks_exact(4)).enumerate() {
        for (mine, theirs) in [a.cx, a.cy, a.w, a.h].iter().zip(r) {
            let d = (mine - theirs).abs();
            worst = worst.max(d);
            assert!(d <= 1e-6, "anchor {i}: {a:?} vs {r:?}");
        }
    }
    println!("{} anchors, max abs diff {worst:e}", anchors.len());
}
