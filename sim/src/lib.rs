//! dualdrive's driving world: a deterministic CPU-rendered simulator.
//!
//! A [`World`] is built from a [`WorldConfig`] (seed, condition, camera, traffic, scenario),
//! stepped with [`World::step`] under a [`DriverInput`] and rendered with [`World::render`].
//! Same config and same inputs give the same frames bit for bit: no wall clock, no threads,
//! no hash-map iteration, one deterministic PRNG per concern.

pub mod camera;
pub mod condition;
pub mod dataset;
pub mod ego;
pub mod error;
pub mod math;
pub mod raster;
pub mod render;
pub mod rng;
pub mod road;
pub mod traffic;
pub mod world;

pub use camera::{CameraConfig, Intrinsics, PixelLayout};
pub use condition::{Condition, Road, Scenario, TimeOfDay, Weather};
pub use ego::DriverInput;
pub use error::SimError;
pub use traffic::Category;
pub use world::{DriveStats, GroundTruth, VehicleTruth, World, WorldConfig};
