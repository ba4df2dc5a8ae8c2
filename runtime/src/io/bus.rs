//! CAN backends for the live loop: SocketCAN, and the interface every
//! backend implements (the unit tests script a fake one).
//!
//! Owns [`RawBus`] (read with a timeout, write, reopen), its SocketCAN
//! implementation ([`SocketCanBus`]: classic, or CAN FD on an interface
//! whose MTU allows it, checked at start; kernel filters for the mapped IDs,
//! error frames enabled, a bounded write timeout), and [`RxThread`]: a
//! receive thread that timestamps every frame on the loop's monotonic clock
//! and hands it to the loop through a fixed-capacity SPSC queue (heapless;
//! when full the frame is dropped and counted, never queued without bound).
//! Error frames and bus-off are counted in [`BusStats`]; when the socket
//! fails (interface down, bus-off) the thread reopens it with a back-off,
//! without restarting the process. Everything is allocated at start; the
//! thread's loop allocates nothing per frame and never panics.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

use heapless::spsc::{Consumer, Producer, Queue};
use statedrive_can::frame::CanFrame;

use crate::control::clock::{MonotonicClock, now_us};

/// Received frames the queue holds (one less than its capacity, heapless's rule).
pub const RX_QUEUE_CAPACITY: usize = 512;

/// A bus-level failure.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum BusError {
    /// The interface does not exist or cannot be opened.
    #[error("CAN interface {iface}: {reason}")]
    Open {
        /// The interface name.
        iface: String,
        /// The OS's reason.
        reason: String,
    },
    /// A read or write failed (interface down, buffer full, bus-off).
    #[error("CAN interface {iface}: {op} failed: {reason}")]
    Io {
        /// The interface name.
        iface: String,
        /// `read` or `write`.
        op: &'static str,
        /// The OS's reason.
        reason: String,
    },
}

/// What one read gave.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BusEvent {
    /// A data frame.
    Frame(CanFrame),
    /// An error frame; `bus_off` when the controller went bus-off.
    Error {
        /// The controller is bus-off.
        bus_off: bool,
    },
}

/// A CAN socket, as the loop needs it.
pub trait RawBus: Send {
    /// The next event, or `None` after `timeout`.
    fn read(&mut self, timeout: Duration) -> Result<Option<BusEvent>, BusError>;
    /// Send one frame (bounded by the backend's write timeout).
    fn write(&mut self, frame: &CanFrame) -> Result<(), BusError>;
    /// Close and open the socket again, with the same filters.
    fn reopen(&mut self) -> Result<(), BusError>;
}

/// Counters shared between the receive thread and the loop.
#[derive(Debug, Default)]
pub struct BusStats {
    /// Data frames received and queued.
    pub rx_frames: AtomicU64,
    /// Frames dropped because the queue was full.
    pub rx_dropped: AtomicU64,
    /// Error frames seen.
    pub error_frames: AtomicU64,
    /// Bus-off events seen.
    pub bus_off: AtomicU64,
    /// Socket failures (read errors).
    pub failures: AtomicU64,
    /// Successful reopens.
    pub reopens: AtomicU64,
}

impl BusStats {
    /// Error frames + bus-off + failures: anything that should move the guard.
    pub fn trouble(&self) -> u64 {
        self.error_frames.load(Ordering::Relaxed)
            + self.bus_off.load(Ordering::Relaxed)
            + self.failures.load(Ordering::Relaxed)
    }
}

/// A received frame and its time on the loop's clock.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Received {
    /// The frame.
    pub frame: CanFrame,
    /// Receive time, µs on the shared monotonic clock.
    pub at_us: u64,
}

/// The receive thread and the loop's end of its queue.
pub struct RxThread {
    handle: Option<JoinHandle<()>>,
    stop: Arc<AtomicBool>,
    consumer: Consumer<'static, Received>,
    /// Shared counters.
    pub stats: Arc<BusStats>,
}

fn rx_loop<B: RawBus>(
    mut bus: B,
    mut producer: Producer<'static, Received>,
    clock: MonotonicClock,
    stop: Arc<AtomicBool>,
    stats: Arc<BusStats>,
) {
    let mut backoff = Duration::from_millis(10);
    while !stop.load(Ordering::Relaxed) {
        match bus.read(Duration::from_millis(20)) {
            Ok(None) => {}
            Ok(Some(BusEvent::Frame(frame))) => {
                let item = Received {
                    frame,
                    at_us: now_us(&clock),
                };
                if producer.enqueue(item).is_err() {
                    stats.rx_dropped.fetch_add(1, Ordering::Relaxed);
                } else {
                    stats.rx_frames.fetch_add(1, Ordering::Relaxed);
                }
                backoff = Duration::from_millis(10);
            }
            Ok(Some(BusEvent::Error { bus_off })) => {
                stats.error_frames.fetch_add(1, Ordering::Relaxed);
                if bus_off {
                    stats.bus_off.fetch_add(1, Ordering::Relaxed);
                    log::warn!("CAN bus-off: reopening the socket");
                    if bus.reopen().is_ok() {
                        stats.reopens.fetch_add(1, Ordering::Relaxed);
                    }
                }
            }
            Err(e) => {
                stats.failures.fetch_add(1, Ordering::Relaxed);
                log::warn!("{e}; reopening in {} ms", backoff.as_millis());
                std::thread::sleep(backoff);
                backoff = (backoff * 2).min(Duration::from_secs(1));
                match bus.reopen() {
                    Ok(()) => {
                        stats.reopens.fetch_add(1, Ordering::Relaxed);
                        log::info!("CAN socket reopened");
                    }
                    Err(e) => log::warn!("{e}"),
                }
            }
        }
    }
}

impl RxThread {
    /// Start the receive thread on `bus`, timestamping with `clock`.
    pub fn spawn<B: RawBus + 'static>(bus: B, clock: MonotonicClock) -> std::io::Result<RxThread> {
        // One queue for the life of the process, allocated here, at start.
        let queue: &'static mut Queue<Received, RX_QUEUE_CAPACITY> =
            Box::leak(Box::new(Queue::new()));
        let (producer, consumer) = queue.split();
        let stop = Arc::new(AtomicBool::new(false));
        let stats = Arc::new(BusStats::default());
        let handle = {
            let (stop, stats) = (Arc::clone(&stop), Arc::clone(&stats));
            std::thread::Builder::new()
                .name("can-rx".into())
                .spawn(move || rx_loop(bus, producer, clock, stop, stats))?
        };
        Ok(RxThread {
            handle: Some(handle),
            stop,
            consumer,
            stats,
        })
    }

    /// The next received frame, if any (never blocks).
    pub fn try_recv(&mut self) -> Option<Received> {
        self.consumer.dequeue()
    }

    /// Stop the thread and wait for it.
    pub fn shutdown(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

impl Drop for RxThread {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// The MTU a CAN FD interface has (`CANFD_MTU`, 72); a classic one has 16.
pub const CANFD_MTU: u32 = 72;

/// The MTU of `iface`, read from `/sys/class/net/IFACE/mtu` (start-up I/O).
pub fn interface_mtu(iface: &str) -> Result<u32, BusError> {
    let err = |reason: String| BusError::Open {
        iface: iface.to_string(),
        reason,
    };
    if iface.is_empty() || iface.contains('/') || iface.len() > 15 {
        return Err(err("not an interface name".into()));
    }
    let path = format!("/sys/class/net/{iface}/mtu");
    let text = std::fs::read_to_string(&path).map_err(|e| err(format!("{path}: {e}")))?;
    text.trim()
        .parse()
        .map_err(|_| err(format!("{path}: {:?} is not an MTU", text.trim())))
}

/// The socket: classic CAN only, or CAN FD (classic frames too).
enum Sock {
    Classic(socketcan::CanSocket),
    Fd(socketcan::CanFdSocket),
}

/// SocketCAN, through the `socketcan` crate: a classic socket, or a CAN FD
/// one ([`SocketCanBus::open_fd`]) on an interface whose MTU allows FD.
pub struct SocketCanBus {
    iface: String,
    filters: Vec<(u32, bool)>,
    write_timeout: Duration,
    socket: Sock,
}

fn configure<S: socketcan::Socket + socketcan::SocketOptions>(
    s: &S,
    iface: &str,
    filters: &[(u32, bool)],
    write_timeout: Duration,
) -> Result<(), BusError> {
    use socketcan::CanFilter;
    let err = |reason: String| BusError::Open {
        iface: iface.to_string(),
        reason,
    };
    if filters.is_empty() {
        s.set_filter_drop_all().map_err(|e| err(e.to_string()))?;
    } else {
        let fs: Vec<CanFilter> = filters
            .iter()
            .map(|&(id, ext)| {
                if ext {
                    CanFilter::new(
                        id | libc::CAN_EFF_FLAG,
                        libc::CAN_EFF_MASK | libc::CAN_EFF_FLAG,
                    )
                } else {
                    CanFilter::new(id, libc::CAN_SFF_MASK | libc::CAN_EFF_FLAG)
                }
            })
            .collect();
        s.set_filters(&fs).map_err(|e| err(e.to_string()))?;
    }
    s.set_error_filter(libc::CAN_ERR_MASK)
        .map_err(|e| err(e.to_string()))?;
    s.set_write_timeout(write_timeout)
        .map_err(|e| err(e.to_string()))?;
    Ok(())
}

fn open_socket(
    iface: &str,
    filters: &[(u32, bool)],
    write_timeout: Duration,
    fd: bool,
) -> Result<Sock, BusError> {
    use socketcan::Socket;
    let err = |reason: String| BusError::Open {
        iface: iface.to_string(),
        reason,
    };
    if fd {
        let s = socketcan::CanFdSocket::open(iface).map_err(|e| err(e.to_string()))?;
        configure(&s, iface, filters, write_timeout)?;
        Ok(Sock::Fd(s))
    } else {
        let s = socketcan::CanSocket::open(iface).map_err(|e| err(e.to_string()))?;
        configure(&s, iface, filters, write_timeout)?;
        Ok(Sock::Classic(s))
    }
}

impl SocketCanBus {
    /// Open `iface` for classic CAN, receiving only `filters` (ID,
    /// extended); an empty list receives nothing (a transmit-only socket).
    pub fn open(
        iface: &str,
        filters: &[(u32, bool)],
        write_timeout: Duration,
    ) -> Result<SocketCanBus, BusError> {
        Self::open_with(iface, filters, write_timeout, false)
    }

    /// Open `iface` for CAN FD (and classic) frames: refused, saying so,
    /// unless the interface's MTU is [`CANFD_MTU`].
    pub fn open_fd(
        iface: &str,
        filters: &[(u32, bool)],
        write_timeout: Duration,
    ) -> Result<SocketCanBus, BusError> {
        let mtu = interface_mtu(iface)?;
        if mtu < CANFD_MTU {
            return Err(BusError::Open {
                iface: iface.to_string(),
                reason: format!(
                    "MTU {mtu}: the vehicle interface has CAN FD messages, which need an FD \
                     interface (MTU {CANFD_MTU}: `ip link set {iface} mtu {CANFD_MTU}`, or the \
                     controller's `fd on`)"
                ),
            });
        }
        Self::open_with(iface, filters, write_timeout, true)
    }

    fn open_with(
        iface: &str,
        filters: &[(u32, bool)],
        write_timeout: Duration,
        fd: bool,
    ) -> Result<SocketCanBus, BusError> {
        Ok(SocketCanBus {
            iface: iface.to_string(),
            filters: filters.to_vec(),
            write_timeout,
            socket: open_socket(iface, filters, write_timeout, fd)?,
        })
    }
}

/// The CAN ID of a socketcan frame, without its flag bits.
fn plain_id(raw: u32, extended: bool) -> u32 {
    raw & if extended {
        libc::CAN_EFF_MASK
    } else {
        libc::CAN_SFF_MASK
    }
}

impl RawBus for SocketCanBus {
    fn read(&mut self, timeout: Duration) -> Result<Option<BusEvent>, BusError> {
        use socketcan::{EmbeddedFrame, Frame, Socket};
        let io = |e: std::io::Error| -> Result<Option<BusEvent>, BusError> {
            if matches!(
                e.kind(),
                std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
            ) {
                Ok(None)
            } else {
                Err(BusError::Io {
                    iface: self.iface.clone(),
                    op: "read",
                    reason: e.to_string(),
                })
            }
        };
        let error = |raw: u32| {
            Ok(Some(BusEvent::Error {
                bus_off: raw & libc::CAN_ERR_BUSOFF != 0,
            }))
        };
        match &self.socket {
            Sock::Classic(s) => {
                match s.read_frame_timeout(timeout) {
                    Ok(socketcan::CanFrame::Data(f)) => {
                        let ext = f.is_extended();
                        Ok(CanFrame::new(plain_id(f.raw_id(), ext), ext, f.data())
                            .map(BusEvent::Frame))
                    }
                    Ok(socketcan::CanFrame::Remote(_)) => Ok(None),
                    Ok(socketcan::CanFrame::Error(f)) => error(f.raw_id()),
                    Err(e) => io(e),
                }
            }
            Sock::Fd(s) => {
                match s.read_frame_timeout(timeout) {
                    Ok(socketcan::CanAnyFrame::Normal(f)) => {
                        let ext = f.is_extended();
                        Ok(CanFrame::new(plain_id(f.raw_id(), ext), ext, f.data())
                            .map(BusEvent::Frame))
                    }
                    Ok(socketcan::CanAnyFrame::Fd(f)) => {
                        let ext = f.is_extended();
                        let flags = f.flags().bits();
                        Ok(
                            CanFrame::new_fd(plain_id(f.raw_id(), ext), ext, f.data(), flags)
                                .map(BusEvent::Frame),
                        )
                    }
                    Ok(socketcan::CanAnyFrame::Remote(_)) => Ok(None),
                    Ok(socketcan::CanAnyFrame::Error(f)) => error(f.raw_id()),
                    Err(e) => io(e),
                }
            }
        }
    }

    fn write(&mut self, frame: &CanFrame) -> Result<(), BusError> {
        use socketcan::{EmbeddedFrame, ExtendedId, Id, Socket, StandardId};
        let io = |reason: String| BusError::Io {
            iface: self.iface.clone(),
            op: "write",
            reason,
        };
        let id: Id = if frame.extended {
            ExtendedId::new(frame.id).map(Id::Extended)
        } else {
            u16::try_from(frame.id)
                .ok()
                .and_then(StandardId::new)
                .map(Id::Standard)
        }
        .ok_or_else(|| io(format!("ID {:#x} is not a valid CAN ID", frame.id)))?;
        match &self.socket {
            Sock::Classic(s) => {
                if frame.fd {
                    return Err(io(format!(
                        "{:#x} is a CAN FD frame and the socket is classic",
                        frame.id
                    )));
                }
                let f = socketcan::CanDataFrame::new(id, frame.payload())
                    .ok_or_else(|| io(format!("{:#x}: payload not valid", frame.id)))?;
                s.write_frame(&f).map_err(|e| io(e.to_string()))
            }
            Sock::Fd(s) => {
                let f: socketcan::CanAnyFrame = if frame.fd {
                    let flags = socketcan::id::FdFlags::from_bits_truncate(frame.flags);
                    socketcan::CanFdFrame::with_flags(id, frame.payload(), flags)
                        .ok_or_else(|| io(format!("{:#x}: FD payload not valid", frame.id)))?
                        .into()
                } else {
                    socketcan::CanDataFrame::new(id, frame.payload())
                        .ok_or_else(|| io(format!("{:#x}: payload not valid", frame.id)))?
                        .into()
                };
                s.write_frame(&f).map_err(|e| io(e.to_string()))
            }
        }
    }

    fn reopen(&mut self) -> Result<(), BusError> {
        let fd = matches!(self.socket, Sock::Fd(_));
        self.socket = open_socket(&self.iface, &self.filters, self.write_timeout, fd)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_mtu_check_reads_the_interface_and_refuses_bad_names() {
        // Every Linux host has `lo`; its MTU is far above CAN FD's.
        if std::path::Path::new("/sys/class/net/lo/mtu").exists() {
            assert!(interface_mtu("lo").unwrap() >= CANFD_MTU);
        }
        for bad in ["", "../etc", "a/b", "averyveryverylongname"] {
            let e = interface_mtu(bad).unwrap_err().to_string();
            assert!(e.contains("not an interface name"), "{bad:?}: {e}");
        }
        let e = interface_mtu("nosuchcan9").unwrap_err().to_string();
        assert!(e.contains("/sys/class/net/nosuchcan9/mtu"), "{e}");
    }

    /// A scripted bus for tests: events to read, frames written.
    #[derive(Debug, Default)]
    pub struct FakeBus {
        /// Events `read` returns in order (then timeouts).
        pub script: std::collections::VecDeque<Result<Option<BusEvent>, BusError>>,
        /// Frames written.
        pub written: Arc<std::sync::Mutex<Vec<CanFrame>>>,
        /// Reopens asked for.
        pub reopened: Arc<AtomicU64>,
        /// Whether writes fail.
        pub fail_writes: bool,
    }

    impl RawBus for FakeBus {
        fn read(&mut self, timeout: Duration) -> Result<Option<BusEvent>, BusError> {
            match self.script.pop_front() {
                Some(r) => r,
                None => {
                    std::thread::sleep(timeout.min(Duration::from_millis(1)));
                    Ok(None)
                }
            }
        }

        fn write(&mut self, frame: &CanFrame) -> Result<(), BusError> {
            if self.fail_writes {
                return Err(BusError::Io {
                    iface: "fake0".into(),
                    op: "write",
                    reason: "No buffer space available".into(),
                });
            }
            if let Ok(mut w) = self.written.lock() {
                w.push(*frame);
            }
            Ok(())
        }

        fn reopen(&mut self) -> Result<(), BusError> {
            self.reopened.fetch_add(1, Ordering::Relaxed);
            Ok(())
        }
    }

    fn frame(id: u32) -> BusEvent {
        BusEvent::Frame(CanFrame::new(id, false, &[1, 2, 3]).unwrap())
    }

    fn wait_for(mut cond: impl FnMut() -> bool) {
        for _ in 0..2000 {
            if cond() {
                return;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        panic!("timed out waiting");
    }

    #[test]
    fn frames_reach_the_loop_in_order_with_timestamps() {
        let mut bus = FakeBus::default();
        for id in 1..=10 {
            bus.script.push_back(Ok(Some(frame(id))));
        }
        let mut rx = RxThread::spawn(bus, MonotonicClock::new()).unwrap();
        let mut got = Vec::new();
        wait_for(|| {
            while let Some(r) = rx.try_recv() {
                got.push(r);
            }
            got.len() == 10
        });
        assert_eq!(
            got.iter().map(|r| r.frame.id).collect::<Vec<_>>(),
            (1..=10).collect::<Vec<_>>()
        );
        assert!(got.windows(2).all(|w| w[0].at_us <= w[1].at_us));
        rx.shutdown();
    }

    #[test]
    fn a_flood_is_dropped_and_counted_never_queued_without_bound() {
        let mut bus = FakeBus::default();
        for i in 0..(RX_QUEUE_CAPACITY as u32 * 3) {
            bus.script.push_back(Ok(Some(frame(i % 0x7FF))));
        }
        let mut rx = RxThread::spawn(bus, MonotonicClock::new()).unwrap();
        let stats = Arc::clone(&rx.stats);
        wait_for(|| {
            stats.rx_frames.load(Ordering::Relaxed) + stats.rx_dropped.load(Ordering::Relaxed)
                == RX_QUEUE_CAPACITY as u64 * 3
        });
        assert_eq!(
            stats.rx_frames.load(Ordering::Relaxed),
            RX_QUEUE_CAPACITY as u64 - 1
        );
        assert!(stats.rx_dropped.load(Ordering::Relaxed) > 0);
        let mut n = 0;
        while rx.try_recv().is_some() {
            n += 1;
        }
        assert_eq!(n, RX_QUEUE_CAPACITY - 1);
    }

    #[test]
    fn error_frames_bus_off_and_failures_are_counted_and_the_socket_reopened() {
        let mut bus = FakeBus::default();
        let reopened = Arc::clone(&bus.reopened);
        bus.script
            .push_back(Ok(Some(BusEvent::Error { bus_off: false })));
        bus.script
            .push_back(Ok(Some(BusEvent::Error { bus_off: true })));
        bus.script.push_back(Err(BusError::Io {
            iface: "fake0".into(),
            op: "read",
            reason: "Network is down".into(),
        }));
        bus.script.push_back(Ok(Some(frame(0x1A0))));
        let mut rx = RxThread::spawn(bus, MonotonicClock::new()).unwrap();
        let stats = Arc::clone(&rx.stats);
        wait_for(|| stats.rx_frames.load(Ordering::Relaxed) == 1);
        assert_eq!(stats.error_frames.load(Ordering::Relaxed), 2);
        assert_eq!(stats.bus_off.load(Ordering::Relaxed), 1);
        assert_eq!(stats.failures.load(Ordering::Relaxed), 1);
        assert_eq!(reopened.load(Ordering::Relaxed), 2);
        assert_eq!(stats.trouble(), 4);
        assert_eq!(rx.try_recv().map(|r| r.frame.id), Some(0x1A0));
    }

    #[test]
    fn opening_a_missing_interface_is_a_clear_error() {
        match SocketCanBus::open("nosuchcan9", &[(0x1A0, false)], Duration::from_millis(5)) {
            Err(BusError::Open { iface, .. }) => assert_eq!(iface, "nosuchcan9"),
            Err(other) => panic!("unexpected {other}"),
            Ok(_) => panic!("opened a missing interface"),
        }
    }
}
