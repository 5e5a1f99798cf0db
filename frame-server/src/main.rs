//! Captures frames from a source and publishes them over iceoryx2
fn main() {}
