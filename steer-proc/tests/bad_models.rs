//! Issue test (5) for steer-proc: missing, empty, truncated, random-bytes and wrong-shape ONNX
//! files make the real binary exit non-zero within seconds, with stderr naming the file and the
//! problem.

use inference::testing::{models, Binary};

const BIN: Binary = Binary {
    name: "steer-proc",
    path: env!("CARGO_BIN_EXE_steer-proc"),
};

#[test]
fn missing_file() {
    BIN.assert_refused(
        &BIN.temp_dir("missing").join("no-such-model.onnx"),
        "not found",
    );
}

#[test]
fn empty_file() {
    let dir = BIN.temp_dir("empty");
    BIN.assert_refused(&dir.write("empty.onnx", b""), "empty");
}

#[test]
fn truncated_file() {
    BIN.assert_truncations_refused("pilotnet_modified.onnx");
}

#[test]
fn random_bytes() {
    let dir = BIN.temp_dir("random");
    BIN.assert_refused(
        &dir.write("random.onnx", inference::testing::random_bytes()),
        "onnx",
    );
}

#[test]
fn detector_is_the_wrong_shape() {
    BIN.assert_refused(&models().join("detector.onnx"), "output");
}

#[test]
fn shipped_models_are_accepted() {
    for name in ["pilotnet.onnx", "pilotnet_modified.onnx"] {
        BIN.assert_bench_runs(name);
    }
}

#[test]
fn input_shape_disagreeing_with_metadata() {
    let meta = inference::synthetic::steering_metadata("tiny", 120, 160);
    let bytes = inference::synthetic::steering_model(&meta, [1, 1, 66, 200], 1, 1.0, 0.0);
    let dir = BIN.temp_dir("input-shape");
    BIN.assert_refused(&dir.write("input-shape.onnx", bytes), "shape");
}

#[test]
fn output_shape_wrong() {
    let meta = inference::synthetic::steering_metadata("tiny", 120, 160);
    let bytes = inference::synthetic::steering_model(&meta, [1, 1, 120, 160], 2, 1.0, 0.0);
    let dir = BIN.temp_dir("output-shape");
    BIN.assert_refused(&dir.write("output-shape.onnx", bytes), "shape");
}
