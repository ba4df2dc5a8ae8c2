//! Real-time process setup for the vehicle: locked memory, SCHED_FIFO, CPU
//! affinity, denormals flushed to zero, and the shutdown signals.
//!
//! Owns the few OS calls the live loop makes at start, each optional and
//! each reported as a [`Step`] (done, or the OS's reason it was not), and
//! the shutdown flag the loop polls (SIGINT, SIGTERM, SIGHUP, SIGQUIT), and
//! SIGPIPE's default for the report commands. This is the one module with
//! `unsafe`: libc calls with checked return values, and the FPU control
//! register (and the camera reader thread's wait on a FIFO,
//! [`wait_then_block`]). Called at start only; nothing here runs on the tick except
//! [`shutdown_requested`] (an atomic load) and [`minor_page_faults`].

#![allow(unsafe_code)]

use std::sync::atomic::{AtomicBool, Ordering};

/// One set-up step's outcome, for the start-up report.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Step {
    /// What was attempted.
    pub name: &'static str,
    /// `Ok(detail)` or `Err(reason)`.
    pub result: Result<String, String>,
}

fn os_error() -> String {
    std::io::Error::last_os_error().to_string()
}

/// SIGPIPE back to its default action, for a command whose output is a
/// report on stdout: a reader that goes away (`statedrive infer … | head`)
/// ends the process as it ends any Unix tool, where Rust's ignored SIGPIPE
/// makes `println!` panic. Not for the live loop (a closed stderr must not
/// kill it before its final safe command) nor the simulator (a closed
/// camera FIFO is an error it reports).
pub fn default_sigpipe() -> Step {
    // SAFETY: signal(2) with a valid signal number and SIG_DFL.
    let r = unsafe { libc::signal(libc::SIGPIPE, libc::SIG_DFL) };
    Step {
        name: "SIGPIPE default",
        result: if r == libc::SIG_ERR {
            Err(os_error())
        } else {
            Ok("a closed stdout ends the process".into())
        },
    }
}

/// `mlockall(MCL_CURRENT | MCL_FUTURE)`: no page of the process is swapped out.
pub fn lock_memory() -> Step {
    // SAFETY: mlockall takes flags only and reports failure by its return value.
    let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
    Step {
        name: "mlockall",
        result: if rc == 0 {
            Ok("current and future pages locked".into())
        } else {
            Err(format!(
                "{} (needs CAP_IPC_LOCK or LimitMEMLOCK=infinity)",
                os_error()
            ))
        },
    }
}

/// SCHED_FIFO at `priority` (1–99) for the calling thread.
pub fn fifo_priority(priority: i32) -> Step {
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: `param` is a valid sched_param for the duration of the call.
    let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
    Step {
        name: "SCHED_FIFO",
        result: if rc == 0 {
            Ok(format!("priority {priority}"))
        } else {
            Err(format!(
                "{} (needs CAP_SYS_NICE or LimitRTPRIO)",
                os_error()
            ))
        },
    }
}

/// Pin the calling thread to `cpu`.
pub fn pin_to_cpu(cpu: usize) -> Step {
    // SAFETY: cpu_set_t is plain data; CPU_ZERO/CPU_SET write inside it, and
    // sched_setaffinity reads `size_of::<cpu_set_t>()` bytes of it.
    let rc = unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_ZERO(&mut set);
        if cpu >= libc::CPU_SETSIZE as usize {
            return Step {
                name: "CPU affinity",
                result: Err(format!("CPU {cpu} is beyond CPU_SETSIZE")),
            };
        }
        libc::CPU_SET(cpu, &mut set);
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set)
    };
    Step {
        name: "CPU affinity",
        result: if rc == 0 {
            Ok(format!("pinned to CPU {cpu}"))
        } else {
            Err(os_error())
        },
    }
}

/// Flush denormals to zero (and treat denormal inputs as zero) on this thread.
pub fn flush_denormals() -> Step {
    #[cfg(target_arch = "x86_64")]
    {
        let mut csr: u32 = 0;
        // SAFETY: stmxcsr/ldmxcsr read and write the SSE control register
        // through a valid local; setting FTZ (bit 15) and DAZ (bit 6) only
        // changes how denormals round.
        unsafe {
            std::arch::asm!("stmxcsr [{}]", in(reg) &mut csr, options(nostack));
            csr |= (1 << 15) | (1 << 6);
            std::arch::asm!("ldmxcsr [{}]", in(reg) &csr, options(nostack));
        }
        Step {
            name: "denormals",
            result: Ok("MXCSR FTZ and DAZ set".into()),
        }
    }
    #[cfg(target_arch = "aarch64")]
    {
        // SAFETY: reads and writes FPCR, setting FZ (bit 24) only.
        unsafe {
            let mut fpcr: u64;
            std::arch::asm!("mrs {}, fpcr", out(reg) fpcr, options(nomem, nostack));
            fpcr |= 1 << 24;
            std::arch::asm!("msr fpcr, {}", in(reg) fpcr, options(nomem, nostack));
        }
        Step {
            name: "denormals",
            result: Ok("FPCR FZ set".into()),
        }
    }
    #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
    Step {
        name: "denormals",
        result: Err("not implemented on this architecture".into()),
    }
}

static SHUTDOWN: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    // Async-signal-safe: one atomic store.
    SHUTDOWN.store(true, Ordering::SeqCst);
}

/// The signals that end the loop cleanly (final safe command, logs
/// flushed): a terminal's interrupt, a service manager's stop, a closed
/// terminal and a quit key, none of which may end the process without the
/// final command.
pub const SHUTDOWN_SIGNALS: [(libc::c_int, &str); 4] = [
    (libc::SIGINT, "SIGINT"),
    (libc::SIGTERM, "SIGTERM"),
    (libc::SIGHUP, "SIGHUP"),
    (libc::SIGQUIT, "SIGQUIT"),
];

/// Make the [`SHUTDOWN_SIGNALS`] set the shutdown flag instead of killing
/// the process.
pub fn install_shutdown_signals() -> Step {
    let handler: extern "C" fn(libc::c_int) = on_signal;
    // SAFETY: installs an async-signal-safe handler (one atomic store); the
    // sigaction struct is fully initialised before use.
    let ok = unsafe {
        let mut sa: libc::sigaction = std::mem::zeroed();
        sa.sa_sigaction = handler as usize;
        libc::sigemptyset(&mut sa.sa_mask);
        SHUTDOWN_SIGNALS
            .iter()
            .all(|&(sig, _)| libc::sigaction(sig, &sa, std::ptr::null_mut()) == 0)
    };
    Step {
        name: "signals",
        result: if ok {
            Ok("SIGINT, SIGTERM, SIGHUP and SIGQUIT stop the loop cleanly".into())
        } else {
            Err(os_error())
        },
    }
}

/// Whether one of the [`SHUTDOWN_SIGNALS`] arrived.
pub fn shutdown_requested() -> bool {
    SHUTDOWN.load(Ordering::Relaxed)
}

/// Wait until `file` (a FIFO or device opened non-blocking) has data or its
/// writer has come and gone (`poll`, retried on EINTR), then make its reads
/// blocking. For the camera's reader thread: a FIFO opened non-blocking has
/// a reader at once (a writer's open succeeds), and reads end-of-file until
/// a writer comes, so the thread waits here instead, then reads blocking.
pub fn wait_then_block(file: &std::fs::File) -> std::io::Result<()> {
    use std::os::fd::AsRawFd;
    let fd = file.as_raw_fd();
    let mut p = libc::pollfd {
        fd,
        events: libc::POLLIN,
        revents: 0,
    };
    loop {
        // SAFETY: one valid pollfd we own, for the length given.
        let rc = unsafe { libc::poll(&mut p, 1, -1) };
        if rc >= 0 {
            break;
        }
        let e = std::io::Error::last_os_error();
        if e.kind() != std::io::ErrorKind::Interrupted {
            return Err(e);
        }
    }
    // SAFETY: fcntl on a descriptor `file` keeps open; flags read, then written.
    let ok = unsafe {
        let flags = libc::fcntl(fd, libc::F_GETFL);
        flags >= 0 && libc::fcntl(fd, libc::F_SETFL, flags & !libc::O_NONBLOCK) == 0
    };
    if ok {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

/// Minor page faults of the process so far (`getrusage`), 0 if unavailable.
pub fn minor_page_faults() -> u64 {
    // SAFETY: getrusage writes into a zeroed rusage we own.
    unsafe {
        let mut ru: libc::rusage = std::mem::zeroed();
        if libc::getrusage(libc::RUSAGE_SELF, &mut ru) == 0 {
            ru.ru_minflt as u64
        } else {
            0
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn denormals_flush_to_zero_after_the_step() {
        let step = std::thread::spawn(|| {
            let s = flush_denormals();
            let tiny = std::hint::black_box(f32::MIN_POSITIVE);
            (s, std::hint::black_box(tiny) / 4.0)
        })
        .join()
        .unwrap();
        assert!(step.0.result.is_ok());
        assert_eq!(step.1, 0.0, "a denormal result is flushed");
    }

    #[test]
    fn steps_report_success_or_the_reason() {
        // These may be refused without privileges; either way they report.
        // (On a thread of its own: they change the calling thread only.
        // mlockall is process-wide and is not called from tests.)
        let steps = std::thread::spawn(|| [pin_to_cpu(0), fifo_priority(10)])
            .join()
            .unwrap();
        for s in steps {
            match &s.result {
                Ok(d) => assert!(!d.is_empty()),
                Err(e) => assert!(!e.is_empty(), "{}", s.name),
            }
        }
        assert!(pin_to_cpu(100_000).result.is_err());
        assert!(minor_page_faults() > 0);
    }
}
