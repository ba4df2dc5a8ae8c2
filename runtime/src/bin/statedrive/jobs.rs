//! The world's long commands' machinery (`world collect`, `world
//! benchmark`): worker threads that stop together on the first failure,
//! `--shard I/N`, and the progress bar. A tool's, not the vehicle's: it
//! spawns threads and writes to stderr.

use std::sync::Mutex;

use anyhow::{Result, bail};

/// `--shard I/N`: this machine's share of the episodes.
pub(crate) fn shard(s: &str) -> Result<(u64, u64), String> {
    let (i, n) = s
        .split_once('/')
        .ok_or_else(|| format!("{s:?} is not I/N"))?;
    let (i, n): (u64, u64) = (
        i.parse().map_err(|_| format!("{i:?} is not a number"))?,
        n.parse().map_err(|_| format!("{n:?} is not a number"))?,
    );
    if n == 0 || i >= n {
        return Err(format!("shard {i}/{n}: want 0 <= I < N"));
    }
    Ok((i, n))
}

/// Run `worker` on `jobs` threads (no more than `total`, at least one),
/// each told by `stopped()` once another has failed; the first failure is
/// the result.
pub(crate) fn on_threads<W>(jobs: u64, total: usize, worker: W) -> Result<()>
where
    W: Fn(&dyn Fn() -> bool) -> Result<()> + Sync,
{
    let failure: Mutex<Option<anyhow::Error>> = Mutex::new(None);
    std::thread::scope(|scope| {
        for _ in 0..jobs.min(total as u64).max(1) {
            scope.spawn(|| {
                let stopped = || failure.lock().map(|f| f.is_some()).unwrap_or(true);
                if let Err(e) = worker(&stopped)
                    && let Ok(mut f) = failure.lock()
                {
                    f.get_or_insert(e);
                }
            });
        }
    });
    match failure.into_inner() {
        Ok(None) => Ok(()),
        Ok(Some(e)) => Err(e),
        Err(_) => bail!("a worker thread panicked"),
    }
}

/// A progress bar on stderr when it is a terminal (redrawn at most every
/// 200 ms); nothing otherwise, where the per-episode lines are the record.
pub(crate) struct Bar {
    on: bool,
    start: std::time::Instant,
    last: Mutex<f64>,
}

impl Bar {
    pub(crate) fn new() -> Bar {
        use std::io::IsTerminal;
        Bar {
            on: std::io::stderr().is_terminal(),
            start: std::time::Instant::now(),
            last: Mutex::new(-1.0),
        }
    }

    pub(crate) fn show(&self, done: usize, total: usize, frames: usize) {
        if !self.on {
            return;
        }
        let t = self.start.elapsed().as_secs_f64();
        let Ok(mut last) = self.last.lock() else {
            return;
        };
        if t - *last < 0.2 {
            return;
        }
        *last = t;
        let filled = (30 * done).checked_div(total).unwrap_or(0);
        eprint!(
            "\r[{}{}] {done}/{total} episodes, {frames} frames, {:.0} frames/s   ",
            "#".repeat(filled),
            ".".repeat(30 - filled),
            frames as f64 / t.max(1e-3)
        );
    }

    pub(crate) fn clear(&self) {
        if self.on {
            eprint!("\r{}\r", " ".repeat(80));
        }
    }
}
