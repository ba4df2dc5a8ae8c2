//! Clocks for the control loop, as `embedded-time` clocks in microseconds:
//! the monotonic clock for the vehicle and a manual clock for tests and
//! replay (which runs on the episode's time).
//!
//! Owns [`MonotonicClock`], [`ManualClock`] and [`now_us`]. The control core
//! never reads a clock: the loop reads one of these and passes the time in.

use std::cell::Cell;

use embedded_time::clock::Error;
use embedded_time::fraction::Fraction;
use embedded_time::{Clock, Instant};

/// The host's monotonic clock (`std::time::Instant`), µs since creation.
#[derive(Debug, Clone, Copy)]
pub struct MonotonicClock {
    start: std::time::Instant,
}

impl Default for MonotonicClock {
    fn default() -> Self {
        MonotonicClock::new()
    }
}

impl MonotonicClock {
    /// A clock whose epoch is now.
    pub fn new() -> MonotonicClock {
        MonotonicClock {
            start: std::time::Instant::now(),
        }
    }

    /// The clock's reading, µs, at `t` (a time a source stamped, such as a
    /// camera driver's capture time); 0 for a time before the epoch.
    pub fn us_at(&self, t: std::time::Instant) -> u64 {
        t.saturating_duration_since(self.start).as_micros() as u64
    }
}

impl Clock for MonotonicClock {
    type T = u64;
    const SCALING_FACTOR: Fraction = Fraction::new(1, 1_000_000);

    fn try_now(&self) -> Result<Instant<Self>, Error> {
        Ok(Instant::new(self.start.elapsed().as_micros() as u64))
    }
}

/// A clock that moves only when told to (µs).
#[derive(Debug, Default)]
pub struct ManualClock {
    now: Cell<u64>,
}

impl ManualClock {
    /// A clock at `us`.
    pub fn at(us: u64) -> ManualClock {
        ManualClock { now: Cell::new(us) }
    }

    /// Set the time.
    pub fn set(&self, us: u64) {
        self.now.set(us);
    }

    /// Move the time forward.
    pub fn advance(&self, us: u64) {
        self.now.set(self.now.get().saturating_add(us));
    }
}

impl Clock for ManualClock {
    type T = u64;
    const SCALING_FACTOR: Fraction = Fraction::new(1, 1_000_000);

    fn try_now(&self) -> Result<Instant<Self>, Error> {
        Ok(Instant::new(self.now.get()))
    }
}

/// The clock's time in µs since its epoch (0 if the clock cannot answer).
pub fn now_us<C: Clock<T = u64>>(clock: &C) -> u64 {
    clock
        .try_now()
        .map(|i| i.duration_since_epoch().integer())
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn manual_clock_moves_only_when_told() {
        let c = ManualClock::at(5);
        assert_eq!(now_us(&c), 5);
        c.advance(1_000);
        assert_eq!(now_us(&c), 1_005);
        c.set(42);
        assert_eq!(now_us(&c), 42);
    }

    #[test]
    fn monotonic_clock_does_not_go_back() {
        let c = MonotonicClock::new();
        let a = now_us(&c);
        let b = now_us(&c);
        assert!(b >= a);
    }
}
