//! The runtime in lockstep on a manual clock: the vehicle-side sender
//! (every message at its DBC cycle time), a camera at a fixed rate (or
//! stopped) and the [`Runtime`], advanced from one event to the next. The
//! one loop the control, schedule and soak tests drive; it allocates
//! nothing per event.
#![allow(dead_code)]

use statedrive::Runtime;
use statedrive::control::clock::ManualClock;
use statedrive::control::config::VehicleConfig;
use statedrive::model::policy::Policy;
use statedrive::runtime::Poll;
use statedrive_can::database::Database;
use statedrive_can::frame::CanFrame;
use statedrive_can::mapping::VehicleMapping;
use statedrive_can::vehicle::{Tamper, VehicleSender, VehicleSignals};

/// The default interface, parsed.
pub fn interface() -> (Database, VehicleMapping) {
    let db = Database::parse(statedrive_can::STATEDRIVE_DBC).unwrap();
    let map = VehicleMapping::parse(statedrive_can::STATEDRIVE_MAPPING, &db).unwrap();
    (db, map)
}

/// Camera frames the lockstep feeds: 8 × 6 pixels.
pub const CAMERA: (usize, usize) = (8, 6);

/// What happened at one event time.
pub enum Event<'a> {
    /// The vehicle sent this frame (before the runtime polled).
    Vehicle(&'a CanFrame),
    /// The runtime polled.
    Poll(&'a Poll),
}

/// The runtime, the vehicle and the camera on one manual clock.
pub struct Lockstep<P: Policy> {
    /// The runtime under test.
    pub rt: Runtime<P>,
    /// The vehicle's transmitter.
    pub vehicle: VehicleSender,
    /// What the vehicle reports.
    pub signals: VehicleSignals,
    /// A message the vehicle does not send (index in the DBC), if any.
    pub mute: Option<usize>,
    /// The vehicle sends nothing at all.
    pub silent: bool,
    /// The clock.
    pub clock: ManualClock,
    /// Camera period, µs; `None`: the camera has stopped.
    pub camera_period_us: Option<u64>,
    /// Ask to engage before every poll.
    pub engage: bool,
    next_frame_us: u64,
    seq: u64,
    pixels: Vec<u8>,
    now: u64,
}

impl<P: Policy> Lockstep<P> {
    /// The default interface and config, a camera at `camera_period_us`.
    pub fn new(policy: P, camera_period_us: u64) -> Lockstep<P> {
        let (db, map) = interface();
        Lockstep::with(policy, VehicleConfig::default(), db, map, camera_period_us)
    }

    /// Any interface and config.
    pub fn with(
        policy: P,
        cfg: VehicleConfig,
        db: Database,
        map: VehicleMapping,
        camera_period_us: u64,
    ) -> Lockstep<P> {
        Lockstep {
            rt: Runtime::new(policy, cfg, db.clone(), map.clone(), CAMERA),
            vehicle: VehicleSender::new(db, map),
            signals: VehicleSignals {
                speed: 5.0,
                ..VehicleSignals::default()
            },
            mute: None,
            silent: false,
            clock: ManualClock::at(0),
            camera_period_us: Some(camera_period_us),
            engage: false,
            next_frame_us: 0,
            seq: 0,
            pixels: vec![0; CAMERA.0 * CAMERA.1 * 3],
            now: 0,
        }
    }

    /// The time of the last event, µs.
    pub fn now(&self) -> u64 {
        self.now
    }

    /// Stop the camera, or start it again with its next frame at `from_us`.
    pub fn camera(&mut self, period_us: Option<u64>, from_us: u64) {
        self.camera_period_us = period_us;
        self.next_frame_us = from_us;
    }

    /// Run every event up to and including `until_us`, telling `on` about
    /// each vehicle frame and each poll.
    pub fn run_until(&mut self, until_us: u64, mut on: impl FnMut(u64, Event<'_>)) {
        loop {
            let t = self.next_event();
            if t > until_us {
                self.now = until_us;
                return;
            }
            self.step(t, &mut on);
        }
    }

    /// The time of the next event: a camera frame, a vehicle frame or a
    /// poll the runtime asks for.
    fn next_event(&self) -> u64 {
        let camera = self
            .camera_period_us
            .map_or(u64::MAX, |_| self.next_frame_us);
        camera
            .min(self.vehicle.next_due_us())
            .min(self.rt.poll_at().max(self.now))
    }

    fn step(&mut self, t: u64, on: &mut impl FnMut(u64, Event<'_>)) {
        self.now = t;
        self.clock.set(t);
        let (mute, silent) = (self.mute, self.silent);
        let (rt, vehicle) = (&mut self.rt, &mut self.vehicle);
        vehicle.poll(
            t,
            &self.signals,
            |mi| Tamper {
                drop: silent || mute == Some(mi),
                ..Tamper::default()
            },
            &mut |f| {
                on(t, Event::Vehicle(&f));
                let _ = rt.receive(&f, t);
            },
        );
        if let Some(period) = self.camera_period_us
            && t >= self.next_frame_us
        {
            self.rt
                .camera_frame(&self.pixels, self.seq, t)
                .expect("camera size");
            self.seq += 1;
            self.next_frame_us = t + period;
        }
        if self.engage {
            self.rt.request_engage();
        }
        let p = self.rt.poll(&self.clock);
        on(t, Event::Poll(&p));
    }

    /// Run until the next tick and return it (engaging if asked).
    pub fn tick(&mut self, engage: bool) -> statedrive::control::TickOutput {
        self.engage = engage;
        let mut out = None;
        while out.is_none() {
            let t = self.next_event();
            assert!(t < u64::MAX, "nothing will ever tick");
            self.step(t, &mut |_, e| {
                if let Event::Poll(p) = e
                    && let Some(tick) = p.tick
                {
                    out = Some(tick);
                }
            });
        }
        self.engage = false;
        out.unwrap()
    }
}
