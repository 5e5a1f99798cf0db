//! Golden test: tract's outputs on the stored inputs equal the stored PyTorch outputs within the
//! fixtures' tolerance (models/fixtures/README.md), for every shipped model.

use std::path::{Path, PathBuf};

use inference::{max_abs_diff, read_f32_file, Expect, ExpectedOutput, Model, Optimisation, Task};

const TOLERANCE: f32 = 1e-4;

fn models_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../models")
}

fn fixture(name: &str) -> Vec<f32> {
    let path = models_dir().join("fixtures").join(name);
    read_f32_file(&path).unwrap_or_else(|e| panic!("fixture {}: {e}", path.display()))
}

/// Runs `model` on its stored input under every plan - `Auto` included: on an AVX2-only CPU it
/// is the runtime's default and its winner may be a plan with our kernels - and asserts the
/// worst error per output.
fn check(model_name: &str, expect: &Expect, outputs: &[&str]) {
    let path = models_dir().join(format!("{model_name}.onnx"));
    let input = fixture(&format!("{model_name}.input.f32"));
    for plan in [
        Optimisation::Plain,
        Optimisation::ConvNhwc,
        Optimisation::Auto,
    ] {
        let mut model = Model::load(&path, expect, plan).unwrap_or_else(|e| panic!("{e}"));
        model
            .fill_input(|x| {
                assert_eq!(x.len(), input.len(), "{model_name}: input size");
                x.copy_from_slice(&input);
            })
            .expect("fill");
        model.run().expect("run");
        for (slot, output) in outputs.iter().enumerate() {
            let reference = fixture(&format!("{model_name}.{output}.f32"));
            let diff = max_abs_diff(model.output(slot), &reference);
            println!(
                "{model_name} {output} ({}): max abs diff {diff:e} over {} values",
                model.plan_kind(),
                reference.len()
            );
            assert!(
                diff <= TOLERANCE,
                "{model_name} {output} ({}): max abs diff {diff} > {TOLERANCE}",
                model.plan_kind()
            );
        }
    }
}

#[test]
fn pilotnet_matches_pytorch() {
    check("pilotnet", &Expect::steering(), &["steering"]);
}

#[test]
fn pilotnet_modified_matches_pytorch() {
    check("pilotnet_modified", &Expect::steering(), &["steering"]);
}

#[test]
fn detector_matches_pytorch() {
    let path = models_dir().join("detector.onnx");
    let file = inference::ModelFile::read(&path).unwrap_or_else(|e| panic!("{e}"));
    let det = file.metadata().detection().expect("detection metadata");
    let a = det.anchors.count();
    let c = det.classes.len();
    let expect = Expect {
        task: Task::Detection,
        outputs: vec![
            ExpectedOutput {
                name: Some("cls_logits".into()),
                shape: vec![1, a, c],
            },
            ExpectedOutput {
                name: Some("bbox_regression".into()),
                shape: vec![1, a, 4],
            },
        ],
    };
    check("detector", &expect, &["cls_logits", "bbox_regression"]);
}
