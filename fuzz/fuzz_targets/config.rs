//! Fuzz `VehicleConfig::parse`: any text is a config or an error, never a
//! panic; a config that parses is one `validate` accepts, whose timeouts
//! in µs do not overflow.
#![no_main]

use libfuzzer_sys::fuzz_target;
use statedrive::control::config::VehicleConfig;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let Ok(c) = VehicleConfig::parse(text) else {
        return;
    };
    assert!(c.validate().is_ok());
    let t = c.timeouts;
    for ms in [
        t.speed_ms,
        t.nav_ms,
        t.overrides_ms,
        t.camera_ms,
        t.deadline_ms,
    ] {
        assert!(ms <= 10_000);
    }
    assert!((1..=100).contains(&t.stale_periods));
    let l = c.limits;
    for v in [l.steer_rate, l.throttle_rate, l.brake_rate] {
        assert!(v.is_finite() && v > 0.0 && v <= 2.0);
    }
    assert!((0.0..=10.0).contains(&c.guard.ccm_margin));
    assert!(c.memory.heap_mb <= 65_536);
});
