//! tract's thread pool: `[policy] threads` for `statedrive run`, `--threads`
//! for `statedrive bench`.
//!
//! Owns the one rayon pool tract's matrix products run on when more than one
//! thread is asked for, built at start (its threads are spawned then, never
//! on the tick). The caller's thread blocks while the workers compute, so a
//! pool of N keeps N cores busy. With `pin_from = Some(C)` (`--cpu C`),
//! worker i is pinned to CPU C + i: without that, workers spawned after the
//! loop's thread was pinned would inherit its single-CPU mask and share one
//! core. A pin that fails is a warning naming the CPU, as `--cpu` is.

use std::sync::Arc;

use anyhow::{Context, Result};
use statedrive::io::rt;
use tract_linalg::multithread::{Executor, set_default_executor};

/// Run tract's matrix products on `threads` threads from now on.
pub fn configure(threads: usize, pin_from: Option<usize>) -> Result<()> {
    if threads <= 1 {
        set_default_executor(Executor::SingleThread);
        return Ok(());
    }
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("tract-mm-{i}"))
        .start_handler(move |i| {
            if let Some(c) = pin_from {
                let step = rt::pin_to_cpu(c + i);
                if let Err(e) = step.result {
                    log::warn!("policy: tract worker {i}: {}: {e}", step.name);
                }
            }
        })
        .build()
        .with_context(|| format!("tract's pool of {threads} threads"))?;
    set_default_executor(Executor::MultiThread(Arc::new(pool)));
    match pin_from {
        Some(c) => log::info!(
            "policy: tract's matrix products on {threads} threads, pinned to CPUs {c}..={}",
            c + threads - 1
        ),
        None => log::info!("policy: tract's matrix products on {threads} threads (not pinned)"),
    }
    Ok(())
}
