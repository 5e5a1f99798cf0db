//! The ego vehicle: a kinematic bicycle in Frenet coordinates with a speed limiter, driven by
//! keys (GTA semantics, the wheel moving at a limited rate) or analog input.

/// What drives the ego for one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DriverInput {
    /// Fraction of the step each key is held, in the order W, A, S, D, space.
    /// W throttle, S brake (reverse once stopped), A/D steer left/right, space handbrake.
    Keys { duty: [f32; 5] },
    /// steer in [-1, 1] (-1 full left, +1 full right), throttle and brake in [0, 1].
    Analog {
        steer: f32,
        throttle: f32,
        brake: f32,
    },
}

impl DriverInput {
    pub const NONE: DriverInput = DriverInput::Keys { duty: [0.0; 5] };
}

impl Default for DriverInput {
    fn default() -> Self {
        DriverInput::NONE
    }
}

pub const WHEELBASE_M: f64 = 2.7;
pub const EGO_LENGTH_M: f32 = 4.5;
pub const EGO_WIDTH_M: f32 = 1.8;
/// Road-wheel angle at full lock at walking pace. Like GTA, the lock shrinks with speed so the
/// same stick travel is usable at any speed: `max_angle(v) = MAX_ANGLE / (1 + (v / 5)^2)`.
pub const MAX_ANGLE_RAD: f64 = 0.6;
const STEER_SPEED_REF: f64 = 5.0;
/// The wheel's slew limit (full range per second) and keyboard response time constant.
const WHEEL_RATE: f64 = 2.5;
const KEY_TAU: f64 = 0.18;
const MAX_ACCEL: f64 = 3.5;
const MAX_BRAKE: f64 = 8.0;
const HANDBRAKE: f64 = 6.0;
const REVERSE_MAX: f64 = 5.0;

pub fn max_wheel_angle(v: f64) -> f64 {
    let r = v.abs() / STEER_SPEED_REF;
    MAX_ANGLE_RAD / (1.0 + r * r)
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ego {
    pub s: f64,
    /// Lateral position of the vehicle centre (positive left of the centreline).
    pub d: f64,
    /// Heading relative to the road tangent (positive = turned left).
    pub psi: f64,
    pub v: f64,
    /// Steering wheel position in [-1, 1], +1 = full right.
    pub wheel: f64,
    pub throttle: f64,
    pub brake: f64,
    pub handbrake: f64,
    /// Speed limiter set point.
    pub limit: f64,
}

impl Ego {
    pub fn new(s: f64, d: f64, v: f64, limit: f64) -> Ego {
        Ego {
            s,
            d,
            psi: 0.0,
            v,
            wheel: 0.0,
            throttle: 0.0,
            brake: 0.0,
            handbrake: 0.0,
            limit,
        }
    }

    /// Applies the input to the controls (wheel slew, keys) over `dt`.
    pub fn apply_input(&mut self, input: &DriverInput, dt: f64) {
        let (target, throttle, brake, hand, keys) = match *input {
            DriverInput::Keys { duty } => {
                let d = duty.map(|x| {
                    if x.is_finite() {
                        x.clamp(0.0, 1.0) as f64
                    } else {
                        0.0
                    }
                });
                // The time-average of the held keys is where the wheel heads; it returns to
                // centre when neither A nor D is held.
                (d[3] - d[1], d[0], d[2], d[4], true)
            }
            DriverInput::Analog {
                steer,
                throttle,
                brake,
            } => {
                let f = |x: f32, lo: f32| {
                    if x.is_finite() {
                        x.clamp(lo, 1.0) as f64
                    } else {
                        0.0
                    }
                };
                (f(steer, -1.0), f(throttle, 0.0), f(brake, 0.0), 0.0, false)
            }
        };
        let want = if keys {
            (target - self.wheel) * (1.0 - (-dt / KEY_TAU).exp())
        } else {
            target - self.wheel
        };
        let max = WHEEL_RATE * dt;
        self.wheel = (self.wheel + want.clamp(-max, max)).clamp(-1.0, 1.0);
        self.throttle = throttle;
        self.brake = brake;
        self.handbrake = hand;
    }

    /// Road-wheel angle (positive turns left).
    pub fn wheel_angle(&self) -> f64 {
        -self.wheel * max_wheel_angle(self.v)
    }

    /// Yaw rate (rad/s, positive turning left) of the kinematic bicycle at the current speed
    /// and road-wheel angle.
    pub fn yaw_rate(&self) -> f64 {
        self.v / WHEELBASE_M * self.wheel_angle().tan()
    }

    /// Integrates the kinematic bicycle over `dt` on a road of curvature `k` at the ego's `s`.
    pub fn integrate(&mut self, k: f64, dt: f64) {
        // Longitudinal: throttle with a limiter, brake, handbrake, rolling drag; S reverses once stopped.
        let mut a;
        if self.v >= -0.01 {
            let headroom = ((self.limit - self.v) / 2.0).clamp(0.0, 1.0);
            a = self.throttle * MAX_ACCEL * headroom * (1.0 - self.v / 70.0).max(0.0);
            a -= 0.05 + 0.0004 * self.v * self.v;
            let stop = self.brake * MAX_BRAKE + self.handbrake * HANDBRAKE;
            if self.v < 0.3 && self.brake > 0.5 && self.throttle < 0.1 {
                a = -self.brake * 2.0; // creeping into reverse
            } else {
                a -= stop;
            }
        } else {
            // Reversing: S accelerates backwards, W brakes.
            a = -self.brake * 2.0 * ((REVERSE_MAX + self.v) / REVERSE_MAX).clamp(0.0, 1.0);
            a += (self.throttle * MAX_BRAKE + self.handbrake * HANDBRAKE + 0.05).min(-self.v / dt);
        }
        let v0 = self.v;
        let mut v1 = v0 + a * dt;
        // Braking never flips the direction of travel by itself.
        if v0 > 0.0 && v1 < 0.0 && !(self.brake > 0.5 && self.throttle < 0.1 && v0 < 0.3) {
            v1 = 0.0;
        }
        self.v = v1;
        let v = 0.5 * (v0 + v1);
        let delta = self.wheel_angle();
        let yaw = v / WHEELBASE_M * delta.tan();
        // Frenet kinematics of a point moving with heading psi relative to the tangent.
        let denom = (1.0 - k * self.d).max(0.1);
        let s_dot = v * self.psi.cos() / denom;
        self.s += s_dot * dt;
        self.d += v * self.psi.sin() * dt;
        self.psi += (yaw - k * s_dot) * dt;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn limiter_holds_speed_and_keys_steer_gradually() {
        let mut e = Ego::new(0.0, 0.0, 0.0, 20.0);
        let full = DriverInput::Keys {
            duty: [1.0, 0.0, 0.0, 0.0, 0.0],
        };
        for _ in 0..(60 * 30) {
            e.apply_input(&full, 1.0 / 60.0);
            e.integrate(0.0, 1.0 / 60.0);
        }
        assert!(e.v > 18.0 && e.v <= 20.05, "speed {}", e.v);
        // Half duty on D gives about half right lock after a while, not full lock at once.
        let half_d = DriverInput::Keys {
            duty: [0.0, 0.0, 0.0, 0.5, 0.0],
        };
        e.apply_input(&half_d, 1.0 / 60.0);
        assert!(e.wheel > 0.0 && e.wheel < 0.1);
        for _ in 0..120 {
            e.apply_input(&half_d, 1.0 / 60.0);
        }
        assert!((e.wheel - 0.5).abs() < 0.02, "wheel {}", e.wheel);
        // Right wheel turns right: heading decreases.
        e.integrate(0.0, 0.1);
        assert!(e.psi < 0.0);
        // Brake to a stop, then S reverses.
        let s = DriverInput::Keys {
            duty: [0.0, 0.0, 1.0, 0.0, 0.0],
        };
        for _ in 0..(60 * 8) {
            e.apply_input(&s, 1.0 / 60.0);
            e.integrate(0.0, 1.0 / 60.0);
        }
        assert!(
            e.v < 0.0 && e.v > -REVERSE_MAX - 0.1,
            "reverse speed {}",
            e.v
        );
        let nan = DriverInput::Analog {
            steer: f32::NAN,
            throttle: f32::INFINITY,
            brake: -3.0,
        };
        e.apply_input(&nan, 0.1);
        assert!(e.wheel.is_finite() && e.throttle == 0.0 && e.brake == 0.0);
    }
}
