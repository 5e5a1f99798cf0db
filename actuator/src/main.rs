//! Arbitrates steering and braking commands into key presses
fn main() {}
