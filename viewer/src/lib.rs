//! The viewer's drawing code (the binary is `viewer`): exposed as a library so tests can check
//! where the overlay puts things.

pub mod font;
pub mod render;
pub mod stats;
