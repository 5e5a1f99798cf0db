//! dualdrive's driving world: a deterministic CPU-rendered simulator
