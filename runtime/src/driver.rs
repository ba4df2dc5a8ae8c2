//! The driver: the one outer loop around [`Runtime`], for the vehicle and
//! for lockstep alike.
//!
//! Owns what every caller of the runtime used to write for itself:
//!
//! - **the fault policy**, from what an I/O edge saw to the guard's faults:
//!   a camera that failed (closed, errored, stalled, or handed over a frame
//!   of another size) is latched and raised as `CAMERA_ERROR` before every
//!   poll from then on; a bus whose trouble count (error frames, bus-off,
//!   socket failures) rose since the last look raises `BUS_ERROR` at the
//!   next tick; once the camera has failed and the guard has left control
//!   (disengaged or latched), the loop is over ([`Step::done`]);
//! - **the engage policy** ([`Engage`]): never, once (until the first
//!   engaged tick: `statedrive run --engage`, replay), or always (whenever
//!   the guard is disengaged or latched: the closed loop, which counts the
//!   disengagements rather than ending on them);
//! - **the guard's tally** over the run ([`GuardTally`]);
//! - **the lockstep loop** ([`lockstep`]): the vehicle side's next event,
//!   what it sends, the runtime's poll on a manual clock at that time, the
//!   runtime's frames back to the vehicle side and the tick to its sink.
//!   Replay (a recorded episode) and the closed loop (the world) are each a
//!   [`Vehicle`]; the live loop (`statedrive run`) waits on its camera and
//!   its receive thread itself and calls [`Driver::poll`] on the monotonic
//!   clock.
//!
//! Never allocates after [`Driver::new`] (what a [`Vehicle`] does with what
//! it is handed is its own), does no I/O, and never panics. [`lockstep`]
//! reads the wall clock only to tell the vehicle side how long each poll
//! took; the loop's time is the manual clock's.

use core::ops::ControlFlow;

use embedded_time::Clock;
use statedrive_can::e2e::Reject;
use statedrive_can::frame::CanFrame;

use crate::control::TickOutput;
use crate::control::clock::ManualClock;
use crate::control::guard::{Faults, GuardTally, Mode};
use crate::model::policy::Policy;
use crate::runtime::{FrameSizeError, Poll, Runtime};

/// When the driver asks the guard to engage.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Engage {
    /// Never: the guard engages only on the vehicle's own engage input.
    Never,
    /// Before every poll until the first engaged tick, then never again (a
    /// disengagement stands).
    Once,
    /// Before every poll on which the guard is disengaged or latched.
    Always,
}

/// What an I/O edge failed with, kept for the run's end.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CameraFailure {
    /// The source said so (closed, an error, a stall): its words.
    Source(String),
    /// It handed over a frame of another size than the runtime's.
    Size(FrameSizeError),
}

impl core::fmt::Display for CameraFailure {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            CameraFailure::Source(why) => f.write_str(why),
            CameraFailure::Size(e) => write!(f, "{e}"),
        }
    }
}

/// What one [`Driver::poll`] did.
#[derive(Debug, Clone)]
pub struct Step {
    /// The runtime's poll: the tick if one ran, the frames to send now.
    pub poll: Poll,
    /// The loop is over: the camera failed and the guard has left control.
    pub done: bool,
    /// The guard engaged for the first time this run on this tick.
    pub first_engaged: bool,
}

/// The runtime with the fault and engage policies of its loop.
pub struct Driver<P: Policy> {
    rt: Runtime<P>,
    engage: Engage,
    camera_failure: Option<CameraFailure>,
    bus_trouble: u64,
    ever_engaged: bool,
    tally: GuardTally,
}

impl<P: Policy> Driver<P> {
    /// Drive `rt` with this engage policy.
    pub fn new(rt: Runtime<P>, engage: Engage) -> Driver<P> {
        Driver {
            rt,
            engage,
            camera_failure: None,
            bus_trouble: 0,
            ever_engaged: false,
            tally: GuardTally::default(),
        }
    }

    /// A received CAN frame at `at_us`: the runtime's RX checks (a
    /// rejection is counted there and returned for the caller's log).
    pub fn receive(&mut self, frame: &CanFrame, at_us: u64) -> Result<(), Reject> {
        self.rt.receive(frame, at_us)
    }

    /// A camera frame captured at `at_us`. One of another size than the
    /// runtime's is a failed camera (latched, as [`Driver::camera_failed`]),
    /// and the error is returned for the caller's log.
    pub fn camera_frame(&mut self, rgb: &[u8], seq: u64, at_us: u64) -> Result<(), FrameSizeError> {
        let r = self.rt.camera_frame(rgb, seq, at_us);
        if let Err(e) = r
            && self.camera_failure.is_none()
        {
            self.camera_failure = Some(CameraFailure::Size(e));
        }
        r
    }

    /// The camera failed for good (the first failure is the one kept):
    /// `CAMERA_ERROR` before every poll from now on.
    pub fn camera_failed(&mut self, why: CameraFailure) {
        self.camera_failure.get_or_insert(why);
    }

    /// The bus's trouble count so far (error frames, bus-off, socket
    /// failures: a running total). A rise since the last call raises
    /// `BUS_ERROR` at the next tick; returns the rise.
    pub fn bus_trouble(&mut self, total: u64) -> u64 {
        let rise = total.saturating_sub(self.bus_trouble);
        if rise > 0 {
            self.rt.report_faults(Faults::BUS_ERROR);
        }
        self.bus_trouble = self.bus_trouble.max(total);
        rise
    }

    /// When the next poll is needed, µs on the loop's clock
    /// ([`Runtime::poll_at`]).
    pub fn poll_at(&self) -> u64 {
        self.rt.poll_at()
    }

    /// Raise the latched faults, ask to engage as the policy says, and poll
    /// the runtime at the clock's time.
    pub fn poll<C: Clock<T = u64>>(&mut self, clock: &C) -> Step {
        if self.camera_failure.is_some() {
            self.rt.report_faults(Faults::CAMERA_ERROR);
        }
        let ask = match self.engage {
            Engage::Never => false,
            Engage::Once => !self.ever_engaged,
            Engage::Always => matches!(self.rt.mode(), Mode::Disengaged | Mode::Fault),
        };
        if ask {
            self.rt.request_engage();
        }
        let poll = self.rt.poll(clock);
        if let Some(t) = &poll.tick {
            self.tally.add(&t.guard);
        }
        let first_engaged = !self.ever_engaged && self.rt.mode() == Mode::Engaged;
        self.ever_engaged |= first_engaged;
        let done = self.camera_failure.is_some()
            && matches!(self.rt.mode(), Mode::Disengaged | Mode::Fault);
        Step {
            poll,
            done,
            first_engaged,
        }
    }

    /// The camera's failure, if it failed.
    pub fn camera_failure(&self) -> Option<&CameraFailure> {
        self.camera_failure.as_ref()
    }

    /// What the guard did over the run's ticks.
    pub fn tally(&self) -> &GuardTally {
        &self.tally
    }

    /// The runtime.
    pub fn runtime(&self) -> &Runtime<P> {
        &self.rt
    }

    /// The runtime, mutably (its shutdown).
    pub fn runtime_mut(&mut self) -> &mut Runtime<P> {
        &mut self.rt
    }
}

/// What the vehicle side hands the runtime at one instant.
#[derive(Debug, Clone, Copy)]
pub enum Input<'a> {
    /// A CAN frame on the bus.
    Can(&'a CanFrame),
    /// A camera frame (RGB24) and its sequence number.
    Camera {
        /// The pixels.
        rgb: &'a [u8],
        /// The frame's number.
        seq: u64,
    },
}

/// The vehicle side of a lockstep loop: a recorded episode, the world.
pub trait Vehicle {
    /// Why the vehicle side could not go on (a frame that would not load).
    type Error;

    /// When it next has something to do, µs (`u64::MAX` for nothing).
    fn next_event_us(&self) -> u64;

    /// Bring it to `t_us` and hand over what it sends then (CAN frames,
    /// a camera frame) through `send`; `Break` ends the loop (the
    /// episode is over) before the runtime polls.
    fn step(
        &mut self,
        t_us: u64,
        send: &mut dyn FnMut(Input<'_>),
    ) -> Result<ControlFlow<()>, Self::Error>;

    /// A frame the runtime sent at `t_us`.
    fn receive(&mut self, _t_us: u64, _frame: &CanFrame) {}

    /// A tick the runtime ran at `t_us`, its poll taking `wall_us` of
    /// wall-clock time.
    fn tick(&mut self, _t_us: u64, _out: &TickOutput, _wall_us: u64) {}
}

/// Run `driver` against `vehicle` in lockstep from time 0 until the
/// vehicle side ends it, time reaches `end_us`, or the driver is done:
/// each turn goes to the earliest of the vehicle's next event and the
/// runtime's next poll (time never goes back), the vehicle side steps and
/// sends, the runtime polls on a manual clock at that time, and what it
/// sent and ticked goes back to the vehicle side. A CAN frame the runtime
/// rejects is counted by the runtime; a camera frame of the wrong size
/// fails the camera (the driver's fault policy).
pub fn lockstep<P: Policy, V: Vehicle>(
    driver: &mut Driver<P>,
    vehicle: &mut V,
    end_us: u64,
) -> Result<(), V::Error> {
    let clock = ManualClock::at(0);
    let mut last = 0u64;
    loop {
        let t = vehicle.next_event_us().min(driver.poll_at()).max(last);
        if t >= end_us {
            return Ok(());
        }
        last = t;
        let flow = vehicle.step(t, &mut |input| match input {
            // A rejection is the runtime's to count.
            Input::Can(f) => {
                let _ = driver.receive(f, t);
            }
            // A wrong size is latched as a camera failure.
            Input::Camera { rgb, seq } => {
                let _ = driver.camera_frame(rgb, seq, t);
            }
        })?;
        if flow.is_break() {
            return Ok(());
        }
        clock.set(t);
        let started = std::time::Instant::now();
        let step = driver.poll(&clock);
        let wall_us = u64::try_from(started.elapsed().as_micros()).unwrap_or(u64::MAX);
        for f in &step.poll.tx {
            vehicle.receive(t, f);
        }
        if let Some(out) = &step.poll.tick {
            vehicle.tick(t, out, wall_us);
        }
        if step.done {
            return Ok(());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::config::VehicleConfig;
    use crate::model::policy::{PolicyInput, PolicyOutput, ScriptedPolicy};
    use statedrive_can::database::Database;
    use statedrive_can::mapping::VehicleMapping;
    use statedrive_can::vehicle::{Tamper, VehicleSender, VehicleSignals};

    const SIZE: (usize, usize) = (8, 6);
    const CAMERA_US: u64 = 50_000;

    fn go(_: &PolicyInput<'_>) -> PolicyOutput {
        PolicyOutput {
            throttle: 0.3,
            ..PolicyOutput::default()
        }
    }

    type Go = ScriptedPolicy<fn(&PolicyInput<'_>) -> PolicyOutput>;

    fn driver(engage: Engage) -> Driver<Go> {
        let db = Database::parse(statedrive_can::STATEDRIVE_DBC).unwrap();
        let map = VehicleMapping::parse(statedrive_can::STATEDRIVE_MAPPING, &db).unwrap();
        let policy = ScriptedPolicy::new(go as fn(&PolicyInput<'_>) -> PolicyOutput);
        let rt = Runtime::new(policy, VehicleConfig::default(), db, map, SIZE);
        Driver::new(rt, engage)
    }

    /// A car at 5 m/s with a camera at 20 Hz; the camera stops at
    /// `camera_until_us` or hands over frames of the wrong size from
    /// `wrong_size_from_us`; records every tick's mode and faults.
    struct Car {
        sender: VehicleSender,
        next_frame: u64,
        camera_until_us: u64,
        wrong_size_from_us: u64,
        pixels: Vec<u8>,
        ticks: Vec<(u64, Mode, Faults)>,
        received: u64,
    }

    impl Car {
        fn new() -> Car {
            let db = Database::parse(statedrive_can::STATEDRIVE_DBC).unwrap();
            let map = VehicleMapping::parse(statedrive_can::STATEDRIVE_MAPPING, &db).unwrap();
            Car {
                sender: VehicleSender::new(db, map),
                next_frame: 0,
                camera_until_us: u64::MAX,
                wrong_size_from_us: u64::MAX,
                pixels: vec![0; SIZE.0 * SIZE.1 * 3 + 3],
                ticks: Vec::new(),
                received: 0,
            }
        }

        fn modes_after(&self, t_us: u64) -> impl Iterator<Item = &(u64, Mode, Faults)> {
            self.ticks.iter().filter(move |(t, _, _)| *t > t_us)
        }
    }

    impl Vehicle for Car {
        type Error = ();

        fn next_event_us(&self) -> u64 {
            let camera = if self.next_frame < self.camera_until_us {
                self.next_frame
            } else {
                u64::MAX
            };
            camera.min(self.sender.next_due_us())
        }

        fn step(&mut self, t: u64, send: &mut dyn FnMut(Input<'_>)) -> Result<ControlFlow<()>, ()> {
            let signals = VehicleSignals {
                speed: 5.0,
                ..VehicleSignals::default()
            };
            self.sender
                .poll(t, &signals, |_| Tamper::default(), &mut |f| {
                    send(Input::Can(&f))
                });
            if t == self.next_frame && t < self.camera_until_us {
                let n = SIZE.0 * SIZE.1 * 3 + usize::from(t >= self.wrong_size_from_us);
                send(Input::Camera {
                    rgb: &self.pixels[..n],
                    seq: t / CAMERA_US,
                });
                self.next_frame += CAMERA_US;
            }
            Ok(ControlFlow::Continue(()))
        }

        fn receive(&mut self, _t: u64, _frame: &CanFrame) {
            self.received += 1;
        }

        fn tick(&mut self, t: u64, out: &TickOutput, _wall_us: u64) {
            self.ticks.push((t, out.guard.mode, out.guard.faults));
        }
    }

    #[test]
    fn engage_once_engages_and_the_tally_counts_every_tick() {
        let mut d = driver(Engage::Once);
        let mut car = Car::new();
        lockstep(&mut d, &mut car, 2_000_000).unwrap();
        assert!(car.ticks.iter().any(|(_, m, _)| *m == Mode::Engaged));
        assert_eq!(d.tally().ticks, car.ticks.len() as u64);
        let engaged = car
            .ticks
            .iter()
            .filter(|(_, m, _)| *m == Mode::Engaged)
            .count();
        assert_eq!(d.tally().engaged, engaged as u64);
        assert!(car.received > 0, "the runtime's frames reach the vehicle");
    }

    #[test]
    fn engage_never_leaves_the_guard_disengaged() {
        let mut d = driver(Engage::Never);
        let mut car = Car::new();
        lockstep(&mut d, &mut car, 2_000_000).unwrap();
        assert!(!car.ticks.is_empty());
        assert!(car.ticks.iter().all(|(_, m, _)| *m == Mode::Disengaged));
    }

    #[test]
    fn a_failed_camera_raises_camera_error_on_every_tick_and_ends_the_loop_once_out_of_control() {
        let mut d = driver(Engage::Once);
        let mut car = Car::new();
        lockstep(&mut d, &mut car, 1_000_000).unwrap();
        assert_eq!(d.runtime().mode(), Mode::Engaged);
        d.camera_failed(CameraFailure::Source("closed".into()));
        // The loop goes on from where it was, on the same vehicle.
        lockstep(&mut d, &mut car, 60_000_000).unwrap();
        let after: Vec<_> = car.modes_after(1_000_000).collect();
        assert!(!after.is_empty());
        assert!(
            after
                .iter()
                .all(|(_, _, f)| f.contains(Faults::CAMERA_ERROR))
        );
        assert!(after.iter().any(|(_, m, _)| *m == Mode::SoftDisable));
        let (end, mode, _) = *car.ticks.last().unwrap();
        assert!(matches!(mode, Mode::Disengaged | Mode::Fault), "{mode:?}");
        assert!(end < 60_000_000, "done, not run out: {end}");
        // Engage::Once does not re-engage a guard that left control.
        assert_eq!(
            d.camera_failure(),
            Some(&CameraFailure::Source("closed".into()))
        );
    }

    #[test]
    fn a_frame_of_another_size_is_a_failed_camera() {
        let mut d = driver(Engage::Once);
        let mut car = Car::new();
        car.wrong_size_from_us = 1_000_000;
        lockstep(&mut d, &mut car, 60_000_000).unwrap();
        assert!(matches!(d.camera_failure(), Some(CameraFailure::Size(_))));
        assert!(
            car.modes_after(1_000_000)
                .all(|(_, _, f)| f.contains(Faults::CAMERA_ERROR))
        );
        assert!(car.ticks.last().unwrap().0 < 60_000_000);
    }

    #[test]
    fn bus_trouble_raises_bus_error_on_a_rise_only() {
        let mut d = driver(Engage::Never);
        let clock = ManualClock::at(0);
        let px = vec![0u8; SIZE.0 * SIZE.1 * 3];
        let tick = |d: &mut Driver<Go>, t: u64| {
            clock.set(t);
            d.camera_frame(&px, t, t).unwrap();
            d.poll(&clock).poll.tick.unwrap().guard.faults
        };
        assert_eq!(d.bus_trouble(0), 0);
        assert!(!tick(&mut d, 0).contains(Faults::BUS_ERROR));
        assert_eq!(d.bus_trouble(3), 3);
        assert!(tick(&mut d, 50_000).contains(Faults::BUS_ERROR));
        // Raised once: the next tick with no new trouble is clear of it.
        assert_eq!(d.bus_trouble(3), 0);
        assert!(!tick(&mut d, 100_000).contains(Faults::BUS_ERROR));
        // A count that goes back (a reopened socket) is no rise.
        assert_eq!(d.bus_trouble(1), 0);
        assert!(!tick(&mut d, 150_000).contains(Faults::BUS_ERROR));
        assert_eq!(d.bus_trouble(4), 1);
        assert!(tick(&mut d, 200_000).contains(Faults::BUS_ERROR));
    }

    #[test]
    fn engage_always_re_engages_after_the_guard_left_control_and_once_does_not() {
        for (engage, again) in [(Engage::Always, true), (Engage::Once, false)] {
            let mut d = driver(engage);
            let mut car = Car::new();
            lockstep(&mut d, &mut car, 1_000_000).unwrap();
            assert_eq!(d.runtime().mode(), Mode::Engaged, "{engage:?}");
            // A bus fault: soft disable, then latched.
            d.bus_trouble(1);
            lockstep(&mut d, &mut car, 20_000_000).unwrap();
            assert!(d.tally().disengagements >= 1, "{engage:?}");
            let re = car
                .modes_after(1_100_000)
                .skip_while(|(_, m, _)| *m == Mode::Engaged)
                .any(|(_, m, _)| *m == Mode::Engaged);
            assert_eq!(re, again, "{engage:?}");
        }
    }

    #[test]
    fn lockstep_ends_where_the_vehicle_side_says() {
        struct Short(Car, u64);
        impl Vehicle for Short {
            type Error = &'static str;
            fn next_event_us(&self) -> u64 {
                self.0.next_event_us()
            }
            fn step(
                &mut self,
                t: u64,
                send: &mut dyn FnMut(Input<'_>),
            ) -> Result<ControlFlow<()>, &'static str> {
                if t >= self.1 {
                    return Ok(ControlFlow::Break(()));
                }
                self.0.step(t, send).map_err(|()| "no")
            }
            fn tick(&mut self, t: u64, out: &TickOutput, w: u64) {
                self.0.tick(t, out, w);
            }
        }
        let mut d = driver(Engage::Once);
        let mut v = Short(Car::new(), 500_000);
        lockstep(&mut d, &mut v, u64::MAX).unwrap();
        let last = v.0.ticks.last().unwrap().0;
        assert!((450_000..500_000).contains(&last), "{last}");
    }
}
