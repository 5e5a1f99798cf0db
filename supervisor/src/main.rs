//! Starts, watches and restarts the dualdrive processes
fn main() {}
