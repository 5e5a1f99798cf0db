//! Shared model loading (tract-onnx), input preparation from ONNX metadata, timing
