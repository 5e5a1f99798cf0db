//! Issue test (5) for brake-proc: missing, empty, truncated, random-bytes and wrong-shape ONNX
//! files make the real binary exit non-zero within seconds, with stderr naming the file and the
//! problem.

use inference::testing::{models, Binary};

const BIN: Binary = Binary {
    name: "brake-proc",
    path: env!("CARGO_BIN_EXE_brake-proc"),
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
    BIN.assert_truncations_refused("detector.onnx");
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
fn pilotnet_is_the_wrong_kind_of_model() {
    BIN.assert_refused(&models().join("pilotnet.onnx"), "output");
}

#[test]
fn shipped_model_is_accepted() {
    BIN.assert_bench_runs("detector.onnx");
}
