//! Publishes a moving test pattern with steering, braking and actuator state, so the viewer can
//! be tried (and its GIF recording checked) without the real stack:
//!
//!     cargo run --release -p viewer --example fake-stack -- --seconds 10 &
//!     cargo run --release -p viewer -- --scale 4

use std::time::{Duration, Instant};

use anyhow::Result;
use clap::Parser;
use schemas::{
    keys, ActuatorMode, ActuatorState, BrakeCommand, CameraIntrinsics, DetectedBox, DetectionList,
    FrameHeader, PixelFormat, SourceKind, SteerCommand,
};

#[derive(Debug, Parser)]
#[command(about = "Publish fake frames and commands for trying the viewer")]
struct Args {
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
    #[arg(long, default_value_t = 30.0)]
    fps: f64,
}

fn main() -> Result<()> {
    let args = Args::parse();
    let node = schemas::create_node("viewer-fake-stack")?;
    let frames = schemas::frames(&node)?.publisher()?;
    let steer = schemas::steering(&node)?.publisher()?;
    let brake = schemas::braking(&node)?.publisher()?;
    let state = schemas::actuator_state(&node)?.publisher()?;
    let boxes = schemas::detections(&node)?.publisher()?;
    let (w, h) = (160usize, 120usize);
    let start = Instant::now();
    let mut seq = 0u64;
    while start.elapsed().as_secs_f64() < args.seconds {
        let t = start.elapsed().as_secs_f32();
        let now = schemas::monotonic_ns();
        let angle = (t * 0.8).sin() * 0.6;
        let braking = (t * 0.5).sin() > 0.6;
        let header = FrameHeader {
            source_kind: SourceKind::Synthetic,
            source_id: 0,
            format: PixelFormat::Gray8,
            width: w as u32,
            height: h as u32,
            seq,
            capture_ns: now,
            world_ns: now,
            ego_speed_mps: f32::NAN,
            ego_yaw_rate_rps: f32::NAN,
            camera: CameraIntrinsics::UNKNOWN,
        };
        frames.publish(&header, |px| {
            for y in 0..h {
                for x in 0..w {
                    let road = y > h / 2;
                    let stripe = ((x as f32 + t * 40.0) as usize / 8).is_multiple_of(2);
                    px[y * w + x] = match (road, stripe) {
                        (false, _) => 200 - (y as u8),
                        (true, true) => 90,
                        (true, false) => 70,
                    };
                }
            }
        })?;
        let mut s = SteerCommand::new();
        s.angle = angle;
        s.frame_seq = seq;
        s.frame_capture_ns = now;
        s.publish_ns = schemas::monotonic_ns() + 1_000_000;
        s.inference_us = 960;
        s.model_name = schemas::text::FixedText::new("fake-pilotnet");
        steer.send(s)?;
        let mut b = BrakeCommand::new();
        b.brake = if braking { 1.0 } else { 0.0 };
        b.nearest_distance_m = if braking { 8.0 } else { 35.0 };
        b.ttc_s = if braking { 1.2 } else { f32::INFINITY };
        b.frame_capture_ns = now;
        b.publish_ns = schemas::monotonic_ns() + 12_000_000;
        b.detections = 2;
        b.in_lane = braking as u32;
        brake.send(b)?;
        // Two vehicles: one ahead in the lane (close while braking), one in the next lane.
        let (grow, side) = (if braking { 0.12 } else { 0.05 }, (t * 0.3).sin() * 0.1);
        let mut list = DetectionList {
            count: 2,
            frame_seq: seq,
            frame_capture_ns: now,
            publish_ns: schemas::monotonic_ns() + 12_000_000,
            lane_polygon: schemas::trapezoid_outline(
                [0.1, 1.0],
                [0.45, 0.45],
                [0.55, 0.45],
                [0.9, 1.0],
            ),
            ..DetectionList::default()
        };
        list.boxes[0] = DetectedBox {
            x0: 0.5 - grow,
            y0: 0.55 - grow,
            x1: 0.5 + grow,
            y1: 0.6 + grow,
            score: 0.91,
            class: 1,
            in_lane: 1,
            distance_m: if braking { 8.0 } else { 35.0 },
        };
        list.boxes[1] = DetectedBox {
            x0: 0.1 + side,
            y0: 0.5,
            x1: 0.25 + side,
            y1: 0.62,
            score: 0.72,
            class: 2,
            in_lane: 0,
            distance_m: 20.0,
        };
        boxes.send(list)?;
        let mut a = ActuatorState::new();
        a.mode = if braking {
            ActuatorMode::Degraded
        } else {
            ActuatorMode::Normal
        };
        a.time_ns = schemas::monotonic_ns();
        a.keys_held = if braking { keys::S } else { keys::W }
            | if angle < -0.2 {
                keys::A
            } else if angle > 0.2 {
                keys::D
            } else {
                0
            };
        a.reason = schemas::text::FixedText::new(if braking { "fake: brake demo" } else { "" });
        state.send(a)?;
        seq += 1;
        std::thread::sleep(Duration::from_secs_f64(1.0 / args.fps));
    }
    Ok(())
}
