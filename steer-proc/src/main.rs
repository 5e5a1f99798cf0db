//! Steering process: PilotNet on every newest frame
fn main() {}
