//! Braking process: MobileNet-SSD vehicle detection and the brake decision
fn main() {}
