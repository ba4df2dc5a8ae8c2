//! The binary's `log` backend: one line per record on stderr, human by
//! default (`INFO message`), JSON with `--log-json`
//! (`{"t":…,"level":"info","target":…,"msg":…}`).

use std::io::Write as _;
use std::time::{SystemTime, UNIX_EPOCH};

struct Logger {
    json: bool,
}

impl log::Log for Logger {
    fn enabled(&self, m: &log::Metadata<'_>) -> bool {
        m.level() <= log::max_level()
    }

    fn log(&self, r: &log::Record<'_>) {
        if !self.enabled(r.metadata()) {
            return;
        }
        let mut err = std::io::stderr().lock();
        if self.json {
            let t = SystemTime::now()
                .duration_since(UNIX_EPOCH)
                .unwrap_or_default();
            let line = serde_json::json!({
                "t": t.as_secs_f64(),
                "level": r.level().as_str().to_lowercase(),
                "target": r.target(),
                "msg": r.args().to_string(),
            });
            let _ = writeln!(err, "{line}");
        } else {
            let _ = writeln!(err, "{:<5} {}", r.level(), r.args());
        }
    }

    fn flush(&self) {}
}

/// Install the logger (info level; `RUST_LOG=debug|warn|…` changes it).
pub fn init(json: bool) {
    let level = std::env::var("RUST_LOG")
        .ok()
        .and_then(|v| v.parse::<log::LevelFilter>().ok())
        .unwrap_or(log::LevelFilter::Info);
    static HUMAN: Logger = Logger { json: false };
    static JSON: Logger = Logger { json: true };
    if log::set_logger(if json { &JSON } else { &HUMAN }).is_ok() {
        log::set_max_level(level);
    }
}
