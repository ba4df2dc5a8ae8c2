//! The loop: one type, [`Runtime`], that the vehicle (`statedrive run`),
//! replay, the simulator's tests, the soak and the control tests all drive,
//! each with its own clock.
//!
//! Owns the RX store, the control core, the TX encoder, the camera frame
//! the next tick runs on and the TX schedule, in smoltcp's shape: the caller
//! hands over what arrived as it arrives ([`Runtime::receive`] for a CAN
//! frame, [`Runtime::camera_frame`] for a camera frame, [`Runtime::report_faults`]
//! for what an I/O edge saw, [`Runtime::request_engage`]), then calls
//! [`Runtime::poll`] with its clock, which runs the tick if one is due and
//! returns the frames to transmit; [`Runtime::poll_at`] says when the next
//! poll is needed. The clock comes from the caller (monotonic on the
//! vehicle, the episode's in replay, a manual one in tests); the runtime
//! does no I/O.
//!
//! **The schedule** (every rule here, nowhere else):
//! - a tick runs on each new camera frame (the newest wins: frames handed
//!   over between two polls replace each other);
//! - without a new frame, the last frame is ticked again once it is stale
//!   (older than the camera timeout), then every drive period, so the guard
//!   sees the stale camera and its soft-disable ramp moves on;
//! - before the first camera frame nothing ticks; once the camera timeout
//!   has passed since the first poll without one, the status reports
//!   `camera_stale` (a camera that never starts is a fault, not silence);
//! - the drive command (the latest guarded one) goes out every drive period
//!   of the DBC (`DRIVE_COMMAND`, 50 ms), from the first tick on, and the
//!   status heartbeat every status period (100 ms) from the first poll on,
//!   each on a fixed grid whatever the camera rate; a poll that comes late
//!   sends each message once and skips the slots it missed (counted);
//! - the tick at which the policy's warm-up completes is flagged once
//!   ([`Poll::warmed_up`]), for the caller's heap check.
//!
//! After [`Runtime::new`], nothing here allocates (the camera buffer is
//! sized at start, the frames to send come back in a fixed-capacity
//! vector), and nothing panics.

use embedded_time::Clock;
use statedrive_can::database::Database;
use statedrive_can::e2e::Reject;
use statedrive_can::frame::CanFrame;
use statedrive_can::mapping::VehicleMapping;
use statedrive_can::vehicle::next_on_grid;

use crate::control::clock::now_us;
use crate::control::config::VehicleConfig;
use crate::control::guard::{Faults, Mode, SafeCommand, Transition};
use crate::control::{Controller, TickInput, TickOutput};
use crate::io::can::{RxStore, Status, TxEncoder};
use crate::model::policy::Policy;
use crate::model::preprocess::Frame;

/// Frames one poll may transmit: the drive command and the status.
pub const MAX_TX_PER_POLL: usize = 2;

/// A camera frame the runtime was built for another size of.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error(
    "camera frame of {got} bytes; the runtime was built for {width}x{height} RGB24 ({expected} bytes)"
)]
pub struct FrameSizeError {
    /// Bytes handed over.
    pub got: usize,
    /// Bytes of one frame.
    pub expected: usize,
    /// Frame width.
    pub width: usize,
    /// Frame height.
    pub height: usize,
}

/// What one poll did.
#[derive(Debug, Clone)]
pub struct Poll {
    /// The tick, if one ran.
    pub tick: Option<TickOutput>,
    /// Its duration on the caller's clock, µs (0 when none ran).
    pub latency_us: u64,
    /// This tick completed the policy's warm-up (once per run).
    pub warmed_up: bool,
    /// Frames to transmit now, in order.
    pub tx: heapless::Vec<CanFrame, MAX_TX_PER_POLL>,
}

/// One periodic transmission on a fixed grid.
#[derive(Debug, Clone, Copy)]
struct Slot {
    period_us: u64,
    next_us: Option<u64>,
    skipped: u64,
}

impl Slot {
    fn new(period_us: u64) -> Slot {
        Slot {
            period_us,
            next_us: None,
            skipped: 0,
        }
    }

    fn due(&self, now: u64) -> bool {
        self.next_us.is_none_or(|n| now >= n)
    }

    /// Sent at `now`: the next slot of the grid (anchored at the first send).
    fn sent_at(&mut self, now: u64) {
        let due = self.next_us.unwrap_or(now);
        let next = next_on_grid(due, self.period_us, now);
        self.skipped += (next - due) / self.period_us.max(1) - 1;
        self.next_us = Some(next);
    }
}

/// Counters of a run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TxStats {
    /// Drive commands sent.
    pub drive_frames: u64,
    /// Status heartbeats sent.
    pub status_frames: u64,
    /// Drive and status slots skipped because a poll came late.
    pub skipped_slots: u64,
    /// Frames that could not be encoded (a DBC whose message cannot hold the
    /// mapped signals; never with a loaded mapping).
    pub encode_failures: u64,
    /// Frames sent with a value clamped to its signal's range (a tick
    /// latency beyond its signal; never a command, which the guard bounds).
    pub clamped_frames: u64,
}

/// The runtime loop around one policy.
pub struct Runtime<P: Policy> {
    rx: RxStore,
    ctl: Controller<P>,
    tx: TxEncoder,
    cfg: VehicleConfig,
    drive: Slot,
    status: Slot,
    stats: TxStats,
    width: usize,
    height: usize,
    frame: Vec<u8>,
    frame_seq: u64,
    frame_at_us: Option<u64>,
    frame_new: bool,
    last_tick_us: Option<u64>,
    engage: bool,
    disengage: bool,
    faults_pending: Faults,
    command: Option<SafeCommand>,
    mode: Mode,
    faults: Faults,
    last_latency_us: u64,
    warmup_reported: bool,
    first_poll_us: Option<u64>,
}

impl<P: Policy> Runtime<P> {
    /// A runtime for this policy and vehicle, for camera frames of
    /// `width × height` RGB24. `map` is the mapping resolved against `db`
    /// ([`VehicleMapping::parse`]). Allocates the camera buffer; nothing
    /// after.
    pub fn new(
        policy: P,
        cfg: VehicleConfig,
        db: Database,
        map: VehicleMapping,
        (width, height): (usize, usize),
    ) -> Runtime<P> {
        let drive = Slot::new(db.messages()[map.drive_message()].period_us());
        let status = Slot::new(db.messages()[map.status_message()].period_us());
        let rx = RxStore::new(db, map, &cfg.timeouts);
        let ctl = Controller::new(policy, cfg, rx.timeouts());
        Runtime {
            rx,
            ctl,
            tx: TxEncoder::new(),
            cfg,
            drive,
            status,
            stats: TxStats::default(),
            width,
            height,
            frame: vec![0; width.saturating_mul(height).saturating_mul(3)],
            frame_seq: 0,
            frame_at_us: None,
            frame_new: false,
            last_tick_us: None,
            engage: false,
            disengage: false,
            faults_pending: Faults::NONE,
            command: None,
            mode: Mode::Disengaged,
            faults: Faults::NONE,
            last_latency_us: 0,
            warmup_reported: false,
            first_poll_us: None,
        }
    }

    /// A received CAN frame, at its receive time (µs on the loop's clock):
    /// checked and, when accepted, the newest value of what it carries.
    pub fn receive(&mut self, frame: &CanFrame, at_us: u64) -> Result<(), Reject> {
        let r = self.rx.handle(frame, at_us);
        // The mapping's engage inputs ask at the next tick, as --engage does.
        let asked = self.rx.take_requests();
        self.engage |= asked.engage;
        self.disengage |= asked.disengage;
        r
    }

    /// A camera frame (RGB24 at the size the runtime was built for), captured
    /// at `at_us`: copied into the runtime's buffer, the one copy on its way
    /// to the policy; the next poll ticks on it.
    pub fn camera_frame(&mut self, rgb: &[u8], seq: u64, at_us: u64) -> Result<(), FrameSizeError> {
        if rgb.len() != self.frame.len() {
            return Err(FrameSizeError {
                got: rgb.len(),
                expected: self.frame.len(),
                width: self.width,
                height: self.height,
            });
        }
        self.frame.copy_from_slice(rgb);
        self.frame_seq = seq;
        self.frame_at_us = Some(at_us);
        self.frame_new = true;
        Ok(())
    }

    /// Faults an I/O edge saw (a bus error, a failed camera): raised at the
    /// next tick. A lasting failure is reported before every poll.
    pub fn report_faults(&mut self, faults: Faults) {
        self.faults_pending = self.faults_pending.with(faults);
    }

    /// Ask to engage at the next tick (granted only if the guard allows).
    pub fn request_engage(&mut self) {
        self.engage = true;
    }

    /// The time of the next tick if no new camera frame arrives: the last
    /// frame once stale, then every drive period.
    fn retick_at(&self) -> Option<u64> {
        let (at, last) = (self.frame_at_us?, self.last_tick_us?);
        let stale = at
            .saturating_add(self.rx.timeouts().camera_us)
            .saturating_add(1);
        Some(stale.max(last.saturating_add(self.drive.period_us)))
    }

    fn tick_due(&self, now: u64) -> bool {
        self.frame_new || self.retick_at().is_some_and(|t| now >= t)
    }

    /// When the next poll is needed (µs on the loop's clock): a pending
    /// camera frame, the next re-tick of a stale one, the next TX slot.
    /// May be in the past, when something is due now.
    pub fn poll_at(&self) -> u64 {
        let tick = if self.frame_new {
            self.frame_at_us
        } else {
            self.retick_at()
        };
        let drive = self.command.map(|_| self.drive.next_us.unwrap_or(0));
        let status = Some(self.status.next_us.unwrap_or(0));
        [tick, drive, status]
            .into_iter()
            .flatten()
            .min()
            .unwrap_or(u64::MAX)
    }

    /// Run what is due at the clock's time: the tick (if a camera frame is
    /// pending or a stale one is due again), then the drive command and the
    /// status if their slots have come (at the clock's time after the tick).
    pub fn poll<C: Clock<T = u64>>(&mut self, clock: &C) -> Poll {
        let now = now_us(clock);
        let mut out = Poll {
            tick: None,
            latency_us: 0,
            warmed_up: false,
            tx: heapless::Vec::new(),
        };
        if self.tick_due(now) {
            let input = TickInput {
                frame: Frame {
                    width: self.width,
                    height: self.height,
                    rgb: &self.frame,
                },
                frame_seq: self.frame_seq,
                frame_at_us: self.frame_at_us.unwrap_or(now),
                engage_request: core::mem::take(&mut self.engage),
                disengage_request: core::mem::take(&mut self.disengage),
                io_faults: core::mem::replace(&mut self.faults_pending, Faults::NONE),
            };
            let t = self.ctl.step(self.rx.inputs(), &input, now);
            let latency = now_us(clock).saturating_sub(now);
            self.ctl.finish_tick(latency);
            self.frame_new = false;
            self.last_tick_us = Some(now);
            self.command = Some(t.guard.command);
            self.mode = t.guard.mode;
            self.faults = t.guard.faults;
            self.last_latency_us = latency;
            if !self.warmup_reported
                && self.ctl.ticks >= u64::from(self.cfg.guard.warmup_ticks).max(1)
            {
                self.warmup_reported = true;
                out.warmed_up = true;
            }
            out.latency_us = latency;
            out.tick = Some(t);
        }
        let now = now_us(clock);
        let first_poll = *self.first_poll_us.get_or_insert(now);
        if self.frame_at_us.is_none()
            && now.saturating_sub(first_poll) > self.rx.timeouts().camera_us
        {
            self.faults = self.faults.with(Faults::CAMERA_STALE);
        }
        let (db, map) = (self.rx.database(), self.rx.mapping());
        if let Some(cmd) = self.command
            && self.drive.due(now)
        {
            match self.tx.drive(db, map, &cmd) {
                // Capacity 2, and at most the drive and the status go in.
                Some(f) => {
                    let _ = out.tx.push(f);
                    self.stats.drive_frames += 1;
                }
                None => self.stats.encode_failures += 1,
            }
            self.drive.sent_at(now);
        }
        if self.status.due(now) {
            let st = Status::new(
                self.mode,
                self.faults,
                self.last_latency_us as f32 / 1000.0,
                self.ctl.deadline_misses,
            );
            match self.tx.status(db, map, &st) {
                Some(f) => {
                    let _ = out.tx.push(f);
                    self.stats.status_frames += 1;
                }
                None => self.stats.encode_failures += 1,
            }
            self.status.sent_at(now);
        }
        out
    }

    /// Leave control for shutdown: the final drive command (disengaged,
    /// zeros) to send last, and the transition if the guard was in control.
    pub fn shutdown(&mut self) -> (Option<CanFrame>, Option<Transition>) {
        let (cmd, transition) = self.ctl.release();
        self.command = Some(cmd);
        self.mode = Mode::Disengaged;
        let f = self.tx.drive(self.rx.database(), self.rx.mapping(), &cmd);
        (f, transition)
    }

    /// The vehicle config the runtime was built with.
    pub fn config(&self) -> &VehicleConfig {
        &self.cfg
    }

    /// The RX store: inputs, the RX-check table, rejections.
    pub fn rx(&self) -> &RxStore {
        &self.rx
    }

    /// The control core: ticks, deadline misses, frame gaps, the policy.
    pub fn controller(&self) -> &Controller<P> {
        &self.ctl
    }

    /// The guard's state after the last tick.
    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// The faults the status reports: the last tick's, or `camera_stale`
    /// when no camera frame has come within the camera timeout.
    pub fn faults(&self) -> Faults {
        self.faults
    }

    /// The drive command's and the status's periods, µs (from the DBC).
    pub fn tx_periods_us(&self) -> (u64, u64) {
        (self.drive.period_us, self.status.period_us)
    }

    /// The camera frame size the runtime was built for.
    pub fn camera_size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// What the TX schedule sent and skipped.
    pub fn tx_stats(&self) -> TxStats {
        TxStats {
            skipped_slots: self.drive.skipped + self.status.skipped,
            clamped_frames: self.tx.clamped,
            ..self.stats
        }
    }
}
