//! The ego car's dynamics: a kinematic bicycle model driven by CARLA's
//! controls (steer in [−1, 1], throttle and brake in [0, 1]).
//!
//! Owns [`Control`], [`CarState`] and [`Dynamics`] (the constants and
//! [`Dynamics::step`]). The model, and where each constant comes from:
//!
//! - **Size**: 4.6 × 2.16 m (`Car::LENGTH`, `Car::WIDTH`: CARLA's car as
//!   its maintainers give it, carla-simulator/carla issue #64, "460cm long
//!   and 216cm wide"); wheelbase 2.7 m (ours: no CARLA source gives the
//!   Mustang's; a road Mustang's is 2.72 m). The reference point (CARLA's
//!   actor location) is the box's centre, half-way between the axles.
//! - **Steering**: the front wheels turn `steer × 70°` (CARLA 0.8's
//!   `Docs/measurements.md`: "The default Mustang has a maximum steering
//!   angle of 70 degrees"), scaled by CARLA's default steering curve (1 at
//!   rest, 0.5 from 10 km/h on, linear between: `steering_curve [[0, 1],
//!   [10, 0.5]]`, forward speed in km/h as Unreal's vehicles take it), with
//!   no lag. The bicycle turns about its centre: slip angle `β =
//!   atan(tan δ / 2)`, yaw rate `v sin β / (L / 2)`.
//! - **Throttle**: each throttle has a speed it settles at, interpolated
//!   through what CARLA users measured: 0.2 → 14 km/h (imitation-learning
//!   issue #44), 0.5 → 30 km/h and 0.7 → 60 km/h (carla issue #1316), and
//!   1.0 → 120 km/h (ours, beyond any route's speed). Below that speed the
//!   engine pushes `3 m/s² × throttle` (carla-simulator/ros-bridge's
//!   default, "0-100 km/h in 9.2 seconds"), tapering to nothing over the
//!   last 2 m/s.
//! - **Brake**: `8 m/s² × brake` (the ros-bridge's default deceleration).
//! - **Resistance**: rolling 0.098 m/s² (a coefficient of 0.01, the
//!   ros-bridge's) and air `5.4e-4 v²`, so that a car coasting at 90 km/h
//!   slows at 0.44 m/s² as CARLA 0.8.4's did (carla issue #946: −0.435 to
//!   −0.449 m/s²).
//!
//! The car never reverses (speed is clamped at 0). [`Dynamics::step`]
//! integrates in sub-steps of at most 10 ms (explicit Euler), so any tick
//! length gives the same motion to within the sub-step. Pure computation:
//! no allocation, no I/O, no clock; never panics (non-finite controls are
//! taken as 0).

use crate::camera::Pose;

/// The controls, in CARLA's ranges (values outside are clamped; NaN is 0).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Control {
    /// Steering, −1 (full left) to 1 (full right), CARLA's sign.
    pub steer: f64,
    /// Throttle, 0 to 1.
    pub throttle: f64,
    /// Brake, 0 to 1.
    pub brake: f64,
}

impl Control {
    /// The same controls clamped to their ranges, NaN taken as 0.
    pub fn clamped(&self) -> Control {
        let c = |v: f64, lo: f64| if v.is_finite() { v.clamp(lo, 1.0) } else { 0.0 };
        Control {
            steer: c(self.steer, -1.0),
            throttle: c(self.throttle, 0.0),
            brake: c(self.brake, 0.0),
        }
    }
}

/// The car's state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CarState {
    /// Where it is.
    pub pose: Pose,
    /// Forward speed, m/s (never negative).
    pub speed: f64,
    /// Forward acceleration over the last step, m/s².
    pub accel: f64,
    /// Yaw rate over the last step, rad/s (counter-clockwise positive).
    pub yaw_rate: f64,
}

impl CarState {
    /// A car at rest at `pose`.
    pub fn at_rest(pose: Pose) -> CarState {
        CarState {
            pose,
            speed: 0.0,
            accel: 0.0,
            yaw_rate: 0.0,
        }
    }
}

/// The car's size.
pub struct Car;

impl Car {
    /// Length, m.
    pub const LENGTH: f64 = 4.6;
    /// Width, m.
    pub const WIDTH: f64 = 2.16;
    /// Height, m.
    pub const HEIGHT: f64 = 1.45;
    /// Wheelbase, m.
    pub const WHEELBASE: f64 = 2.7;
}

/// The dynamics' constants (see the module's notes for their sources).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Dynamics {
    /// Front wheel angle at full steer, at rest, rad.
    pub max_wheel_angle: f64,
    /// Throttle → settling speed (throttle, km/h), increasing.
    pub settle: [(f64, f64); 5],
    /// Engine push at full throttle, m/s².
    pub max_accel: f64,
    /// The push tapers to 0 over this much speed below the settling
    /// speed, m/s.
    pub taper: f64,
    /// Deceleration at full brake, m/s².
    pub max_brake: f64,
    /// Rolling resistance, m/s².
    pub rolling: f64,
    /// Air drag, 1/m (deceleration `drag · v²`).
    pub drag: f64,
    /// Wheelbase, m.
    pub wheelbase: f64,
}

impl Default for Dynamics {
    fn default() -> Dynamics {
        Dynamics {
            max_wheel_angle: 70f64.to_radians(),
            settle: [
                (0.0, 0.0),
                (0.2, 14.0),
                (0.5, 30.0),
                (0.7, 60.0),
                (1.0, 120.0),
            ],
            max_accel: 3.0,
            taper: 2.0,
            max_brake: 8.0,
            rolling: 0.098,
            drag: 5.4e-4,
            wheelbase: Car::WHEELBASE,
        }
    }
}

/// The longest integration sub-step, s.
const SUBSTEP: f64 = 0.01;

impl Dynamics {
    /// The speed a throttle settles at, m/s.
    pub fn settling_speed(&self, throttle: f64) -> f64 {
        let t = throttle.clamp(0.0, 1.0);
        for w in self.settle.windows(2) {
            let ((t0, v0), (t1, v1)) = (w[0], w[1]);
            if t <= t1 {
                return (v0 + (v1 - v0) * (t - t0) / (t1 - t0)) / 3.6;
            }
        }
        self.settle[self.settle.len() - 1].1 / 3.6
    }

    /// The front wheels' angle for `steer` at `speed`, rad, counter-clockwise
    /// positive (CARLA's positive steer turns right).
    pub fn wheel_angle(&self, steer: f64, speed: f64) -> f64 {
        let kmh = speed * 3.6;
        let curve = 1.0 - 0.5 * (kmh / 10.0).clamp(0.0, 1.0);
        -steer * self.max_wheel_angle * curve
    }

    /// Advance `state` by `dt` seconds under `control`.
    pub fn step(&self, state: &mut CarState, control: &Control, dt: f64) {
        let c = control.clamped();
        if !(dt.is_finite() && dt > 0.0) {
            return;
        }
        let n = (dt / SUBSTEP).ceil().max(1.0);
        let h = dt / n;
        let v_start = state.speed;
        let yaw_start = state.pose.yaw;
        for _ in 0..n as u32 {
            let v = state.speed;
            let settle = self.settling_speed(c.throttle);
            let push = self.max_accel * c.throttle * ((settle - v) / self.taper).clamp(0.0, 1.0);
            let resist = if v > 0.0 {
                self.rolling + self.drag * v * v
            } else {
                0.0
            };
            let a = push - self.max_brake * c.brake - resist;
            let delta = self.wheel_angle(c.steer, v);
            let beta = (delta.tan() / 2.0).atan();
            let (sy, cy) = (state.pose.yaw + beta).sin_cos();
            state.pose.x += v * cy * h;
            state.pose.y += v * sy * h;
            state.pose.yaw += v * beta.sin() / (self.wheelbase / 2.0) * h;
            state.speed = (v + a * h).max(0.0);
        }
        state.accel = (state.speed - v_start) / dt;
        state.yaw_rate = (state.pose.yaw - yaw_start) / dt;
        state.pose.yaw = state.pose.yaw.rem_euclid(std::f64::consts::TAU);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn drive(d: &Dynamics, state: &mut CarState, c: Control, seconds: f64) {
        for _ in 0..(seconds * 20.0) as usize {
            d.step(state, &c, 0.05);
        }
    }

    fn rest() -> CarState {
        CarState::at_rest(Pose {
            x: 0.0,
            y: 0.0,
            yaw: 0.0,
        })
    }

    fn throttle(t: f64) -> Control {
        Control {
            throttle: t,
            ..Control::default()
        }
    }

    #[test]
    fn each_throttle_settles_near_the_speed_carla_users_measured() {
        let d = Dynamics::default();
        for (t, kmh) in [(0.2, 14.0), (0.5, 30.0), (0.7, 60.0)] {
            let mut s = rest();
            drive(&d, &mut s, throttle(t), 90.0);
            let got = s.speed * 3.6;
            assert!(
                got > kmh * 0.9 && got <= kmh,
                "throttle {t}: {got} km/h, want about {kmh}"
            );
        }
    }

    #[test]
    fn full_throttle_pulls_at_3_m_s2_and_full_brake_stops_at_8() {
        let d = Dynamics::default();
        let mut s = rest();
        drive(&d, &mut s, throttle(1.0), 5.0);
        // 3 m/s² less resistance: 13.5 to 15 m/s after 5 s.
        assert!((13.5..15.0).contains(&s.speed), "{}", s.speed);
        // From 36 km/h, full brake: v² / (2 · 8) = 6.25 m, a little less
        // with resistance.
        let mut s = rest();
        s.speed = 10.0;
        let brake = Control {
            brake: 1.0,
            ..Control::default()
        };
        drive(&d, &mut s, brake, 3.0);
        assert_eq!(s.speed, 0.0);
        assert!(
            (5.9..6.3).contains(&s.pose.x),
            "stopped after {} m",
            s.pose.x
        );
    }

    #[test]
    fn coasting_at_90_kmh_slows_as_carla_did() {
        let d = Dynamics::default();
        let mut s = rest();
        s.speed = 25.0;
        d.step(&mut s, &Control::default(), 0.1);
        assert!((-0.46..-0.42).contains(&s.accel), "{}", s.accel);
    }

    #[test]
    fn steering_turns_right_for_positive_steer_on_the_bicycles_circle() {
        let d = Dynamics::default();
        let mut s = rest();
        s.speed = 5.0;
        let c = Control {
            steer: 0.2,
            throttle: 0.35,
            brake: 0.0,
        };
        drive(&d, &mut s, c, 2.0);
        assert!(s.yaw_rate < 0.0, "positive steer turns clockwise (right)");
        // On a circle of radius (L / 2) / sin β.
        let delta = d.wheel_angle(0.2, s.speed);
        let beta = (delta.tan() / 2.0).atan();
        let want = s.speed * beta.sin() / (Car::WHEELBASE / 2.0);
        assert!((s.yaw_rate - want).abs() < 0.02, "{} {want}", s.yaw_rate);
        // Faster, the steering curve halves the wheels' angle.
        assert!((d.wheel_angle(1.0, 20.0) - -35f64.to_radians()).abs() < 1e-12);
        assert!((d.wheel_angle(-1.0, 0.0) - 70f64.to_radians()).abs() < 1e-12);
    }

    #[test]
    fn one_tick_or_many_give_the_same_motion_and_bad_controls_do_nothing_wild() {
        let d = Dynamics::default();
        let c = Control {
            steer: -0.1,
            throttle: 0.6,
            brake: 0.0,
        };
        let (mut a, mut b) = (rest(), rest());
        d.step(&mut a, &c, 0.1);
        for _ in 0..10 {
            d.step(&mut b, &c, 0.01);
        }
        assert!((a.pose.x - b.pose.x).abs() < 1e-12 && (a.speed - b.speed).abs() < 1e-12);
        let mut s = rest();
        let nan = Control {
            steer: f64::NAN,
            throttle: f64::INFINITY,
            brake: -3.0,
        };
        d.step(&mut s, &nan, 0.1);
        assert!(s.speed.is_finite() && s.pose.x.is_finite());
        assert_eq!(nan.clamped(), Control::default());
        d.step(&mut s, &c, f64::NAN);
        d.step(&mut s, &c, -1.0);
        assert!(s.pose.x.is_finite());
    }
}
