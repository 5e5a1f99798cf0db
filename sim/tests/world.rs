//! Determinism and occlusion-aware boxes, through the public API.

use sim::{CameraConfig, Condition, DriverInput, PixelLayout, Scenario, World, WorldConfig};

fn world(seed: u64, cond: &str, layout: PixelLayout) -> World {
    let mut cfg = WorldConfig::new(seed, cond.parse::<Condition>().expect("condition"));
    cfg.camera = CameraConfig {
        layout,
        ..CameraConfig::default()
    };
    cfg.expert_noise = 1.0;
    cfg.scenario = Scenario::CutIn;
    World::new(cfg).expect("world")
}

/// Frame hashes of a short drive mixing expert and key inputs at uneven dt.
fn hashes(seed: u64, cond: &str) -> Vec<u64> {
    let mut w = world(seed, cond, PixelLayout::Gray8);
    let mut buf = vec![0u8; w.camera().frame_bytes()];
    let mut out = Vec::new();
    for k in 0..90 {
        let input = if k % 30 < 20 {
            w.expert_input()
        } else {
            DriverInput::Keys {
                duty: [0.6, 0.0, 0.0, 0.3, 0.0],
            }
        };
        w.step(&input, if k % 2 == 0 { 1.0 / 30.0 } else { 1.0 / 10.0 });
        if k % 3 == 0 {
            w.render(&mut buf);
            out.push(sim::rng::fnv1a(&buf) ^ w.ground_truth().vehicles.len() as u64);
        }
    }
    out
}

#[test]
fn same_seed_and_inputs_give_identical_frames() {
    for cond in ["city-night-rain", "highway-day-sunny"] {
        let a = hashes(11, cond);
        let b = hashes(11, cond);
        assert_eq!(a, b, "{cond}: frames differ between identical runs");
        let c = hashes(12, cond);
        assert_ne!(a, c, "{cond}: another seed should give another drive");
    }
}

#[test]
fn boxes_hold_exactly_their_vehicles_pixels_and_fit_the_geometry() {
    let mut checked = 0;
    for cond in Condition::paper_eight() {
        let mut w = world(3, &cond.to_string(), PixelLayout::Rgb8);
        let (width, height) = (w.camera().width as usize, w.camera().height as usize);
        let mut buf = vec![0u8; w.camera().frame_bytes()];
        for k in 0..300 {
            let i = w.expert_input();
            w.step(&i, 1.0 / 30.0);
            if k % 25 != 0 {
                continue;
            }
            w.render(&mut buf);
            let gt = w.ground_truth();
            let ids = w.id_buffer().to_vec();
            for v in &gt.vehicles {
                let [x, y, bw, bh] = v.bbox;
                let mut n = 0u32;
                for (p, &id) in ids.iter().enumerate() {
                    if id == v.id {
                        let (px, py) = ((p % width) as f32, (p / width) as f32);
                        assert!(
                            px >= x && px < x + bw && py >= y && py < y + bh,
                            "{cond}: pixel of {} outside its box",
                            v.id
                        );
                        n += 1;
                    }
                }
                assert_eq!(n, v.pixels, "{cond}: pixel count of vehicle {}", v.id);
                assert!(x >= 0.0 && y >= 0.0 && x + bw <= width as f32 && y + bh <= height as f32);
                // The visible pixels lie inside the projection of the vehicle's cuboid.
                if let Some([px, py, pw, ph]) = w.projected_box(v.id) {
                    let tol = 1.0;
                    assert!(
                        x >= px.floor() - tol
                            && y >= py.floor() - tol
                            && x + bw <= (px + pw).ceil() + tol
                            && y + bh <= (py + ph).ceil() + tol,
                        "{cond}: vehicle {} box {:?} outside its projection {:?}",
                        v.id,
                        v.bbox,
                        [px, py, pw, ph]
                    );
                    checked += 1;
                }
                assert!(v.distance_m >= 0.0 && v.distance_m < 400.0);
            }
        }
    }
    assert!(checked > 50, "too few boxes checked: {checked}");
}

#[test]
fn intrinsics_project_the_road_ahead_below_the_horizon() {
    let w = world(1, "highway-day-sunny", PixelLayout::Gray8);
    let i = w.intrinsics();
    assert_eq!(i.cx, 80.0);
    assert!(i.fx > 100.0 && i.fx < 200.0);
    // Ground point 30 m ahead projects at v = cy + fy * tan(pitch + atan(h / 30)).
    let v = i.cy + i.fy * (i.pitch_rad + (i.height_m / 30.0).atan()).tan();
    assert!(v > i.cy && v < 120.0);
}

/// Rendering is an observation: how often (or whether) a world was rendered before must change
/// neither its future nor the next frame (lockstep warm-ups render still frames; `sim collect`
/// renders every third tick).
#[test]
fn rendering_does_not_change_the_world_or_later_frames() {
    for cond in ["city-night-rain", "highway-day-rain"] {
        let mut often = world(9, cond, PixelLayout::Rgb8);
        let mut never = world(9, cond, PixelLayout::Rgb8);
        let mut buf = vec![0u8; often.camera().frame_bytes()];
        for _ in 0..120 {
            for _ in 0..3 {
                often.render(&mut buf);
            }
            let a = often.expert_input();
            let b = never.expert_input();
            often.step(&a, 1.0 / 30.0);
            never.step(&b, 1.0 / 30.0);
        }
        let mut last_often = vec![0u8; buf.len()];
        let mut last_never = vec![0u8; buf.len()];
        often.render(&mut last_often);
        never.render(&mut last_never);
        assert_eq!(
            often.ground_truth().lateral_offset_m,
            never.ground_truth().lateral_offset_m,
            "{cond}: rendering changed the drive"
        );
        assert!(
            last_often == last_never,
            "{cond}: earlier renders changed a later frame"
        );
    }
}
