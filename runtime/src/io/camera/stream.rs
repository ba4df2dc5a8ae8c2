//! [`Stream`]: the triple-buffered frame stream a reader thread fills,
//! from a byte stream (stdin, a FIFO, a file) or a V4L2 device; the newest
//! complete frame wins. Its reader thread does the I/O; the loop's side,
//! [`FrameSource::next_frame`], swaps buffers and allocates nothing.

use std::io::Read;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use super::{CameraError, CameraFrame, FrameSource};
use crate::io::frame::{check_fps, frame_bytes};
use crate::io::pixels::{self, PixelFormat};
use crate::io::v4l2;

#[derive(Debug)]
struct Shared {
    /// The newest complete frame not yet taken: buffer index and metadata.
    ready: Option<(usize, Meta)>,
    /// Buffer index the loop holds.
    held: usize,
    /// The reader's error or end, once.
    ended: Option<CameraError>,
    dropped: u64,
}

/// What a producer says about a frame it filled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Meta {
    seq: u64,
    captured: Option<Instant>,
    /// Frames the source lost before this one (a driver's sequence gap).
    lost: u64,
}

/// One step of a producer.
enum Fill {
    /// The buffer holds a whole new frame.
    Frame(Meta),
    /// Nothing yet (a bounded wait ran out); asked again.
    Idle,
    /// The stream closed cleanly, between frames.
    End,
    /// The stream failed.
    Failed(String),
}

/// What fills frame buffers on the reader thread: a byte stream or a
/// V4L2 device.
trait Producer: Send {
    fn fill(&mut self, buf: &mut [u8]) -> Fill;
}

/// Makes the producer ready in the reader thread: a FIFO waits there for
/// its writer, never in the loop (or its signal handling).
type Opener = Box<dyn FnOnce() -> Result<Box<dyn Producer>, String> + Send>;

/// Frames filled by a reader thread into three buffers allocated at start,
/// newest wins: the raw-stream and the V4L2 sources.
pub struct Stream {
    width: usize,
    height: usize,
    buffers: Arc<[Mutex<Vec<u8>>; 3]>,
    shared: Arc<(Mutex<Shared>, Condvar)>,
    current: Vec<u8>,
    name: String,
    stop: Arc<AtomicBool>,
    /// Joined on drop where the producer returns to check `stop` (V4L2:
    /// the device stops streaming before the source is gone). A byte
    /// stream's reader may block in `read` for ever and is left detached.
    join: Option<std::thread::JoinHandle<()>>,
}

fn reader_loop(
    open: Opener,
    len: usize,
    buffers: Arc<[Mutex<Vec<u8>>; 3]>,
    shared: Arc<(Mutex<Shared>, Condvar)>,
    stop: Arc<AtomicBool>,
    name: String,
) {
    let (lock, cv) = &*shared;
    let fail = |e: CameraError| {
        if let Ok(mut s) = lock.lock() {
            s.ended = Some(e);
            cv.notify_all();
        }
    };
    let mut producer = match open() {
        Ok(p) => p,
        Err(problem) => {
            return fail(CameraError::Source {
                source_name: name,
                problem,
            });
        }
    };
    while !stop.load(Ordering::Relaxed) {
        // A buffer neither ready nor held by the loop.
        let target = {
            let Ok(s) = lock.lock() else { return };
            (0..3)
                .find(|&i| Some(i) != s.ready.map(|r| r.0) && i != s.held)
                .unwrap_or(0)
        };
        let result = match buffers[target].lock() {
            Ok(mut buf) => producer.fill(&mut buf[..len]),
            Err(_) => return,
        };
        match result {
            Fill::Frame(meta) => {
                let Ok(mut s) = lock.lock() else { return };
                if s.ready.is_some() {
                    s.dropped += 1;
                }
                s.dropped += meta.lost;
                s.ready = Some((target, meta));
                cv.notify_all();
            }
            Fill::Idle => {}
            Fill::End => return fail(CameraError::Closed(name)),
            Fill::Failed(problem) => {
                return fail(CameraError::Source {
                    source_name: name,
                    problem,
                });
            }
        }
    }
}

/// RGB24 frames from a byte stream, counted, a regular file paced.
struct ByteProducer {
    input: Box<dyn Read + Send>,
    pace: Option<Duration>,
    seq: u64,
    started: Option<Instant>,
}

impl Producer for ByteProducer {
    fn fill(&mut self, buf: &mut [u8]) -> Fill {
        if let Some(p) = self.pace {
            let started = *self.started.get_or_insert_with(Instant::now);
            let due = started + p * (self.seq as u32);
            if let Some(wait) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(wait);
            }
        }
        match read_frame(&mut self.input, buf) {
            Ok(true) => {
                let meta = Meta {
                    seq: self.seq,
                    captured: None,
                    lost: 0,
                };
                self.seq += 1;
                Fill::Frame(meta)
            }
            Ok(false) => Fill::End,
            Err(problem) => Fill::Failed(problem),
        }
    }
}

/// Read exactly one frame: `Ok(true)`, or `Ok(false)` at a clean end, or an
/// error when the stream ends inside a frame.
fn read_frame(input: &mut dyn Read, buf: &mut [u8]) -> Result<bool, String> {
    let mut got = 0;
    while got < buf.len() {
        match input.read(&mut buf[got..]) {
            Ok(0) if got == 0 => return Ok(false),
            Ok(0) => {
                return Err(format!(
                    "cut short: {got} of {} bytes of a frame (wrong size?)",
                    buf.len()
                ));
            }
            Ok(n) => got += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e.to_string()),
        }
    }
    Ok(true)
}

/// A V4L2 device's frames, converted to RGB24, with the driver's sequence
/// numbers (gaps counted as drops) and timestamps.
struct V4lProducer {
    device: v4l2::Device,
    converter: pixels::Converter,
    /// The sequence number of the last frame delivered, for the gaps: a
    /// frame skipped since (corrupted, unconvertible) is in the next gap.
    last: Option<u32>,
    /// Frames the driver marked as errors, skipped.
    errors: u64,
}

/// Frames the driver skipped between sequence numbers `last` and `seq`
/// (the 32-bit counter wraps; a step back, a restart, skipped nothing).
fn sequence_gap(last: Option<u32>, seq: u32) -> u64 {
    match last.map(|last| seq.wrapping_sub(last)) {
        Some(step) if step > 0 && step <= u32::MAX / 2 => u64::from(step - 1),
        _ => 0,
    }
}

/// How long the V4L2 reader waits per `poll`, so that it sees `stop`.
const V4L_POLL: Duration = Duration::from_millis(100);

/// Frames the driver may flag as corrupted in a row before the camera is
/// called failed.
const V4L_ERRORS_IN_A_ROW: u64 = 30;

impl Producer for V4lProducer {
    fn fill(&mut self, buf: &mut [u8]) -> Fill {
        let filled = match self.device.dequeue(V4L_POLL) {
            Ok(Some(f)) => f,
            Ok(None) => return Fill::Idle,
            Err(e) => return Fill::Failed(e),
        };
        let converted = if filled.error {
            Err("flagged as corrupted by the driver".to_string())
        } else {
            self.converter.convert(self.device.data(&filled), buf)
        };
        if let Err(e) = self.device.requeue(filled.index) {
            return Fill::Failed(e);
        }
        if let Err(problem) = converted {
            // A frame lost, not the camera: unless it keeps happening.
            self.errors += 1;
            if self.errors >= V4L_ERRORS_IN_A_ROW {
                return Fill::Failed(format!(
                    "{} frames in a row unreadable, the last: {problem}",
                    self.errors
                ));
            }
            log::warn!(
                "camera {}: frame {} skipped: {problem}",
                self.device.path(),
                filled.sequence
            );
            return Fill::Idle;
        }
        self.errors = 0;
        let lost = sequence_gap(self.last, filled.sequence);
        self.last = Some(filled.sequence);
        // The driver's time as an Instant: its age now, taken from now.
        let captured = self.device.monotonic().then(|| {
            let age = v4l2::monotonic_now().saturating_sub(filled.timestamp);
            Instant::now().checked_sub(age).unwrap_or_else(Instant::now)
        });
        Fill::Frame(Meta {
            seq: u64::from(filled.sequence),
            captured,
            lost,
        })
    }
}

impl Stream {
    /// Frames of `width × height` from `input`; `pace` paces a file.
    pub fn new(
        input: Box<dyn Read + Send>,
        width: usize,
        height: usize,
        pace: Option<Duration>,
        name: &str,
    ) -> Result<Stream, CameraError> {
        Stream::raw(Box::new(move || Ok(input)), width, height, pace, name)
    }

    fn raw(
        open: Box<dyn FnOnce() -> Result<Box<dyn Read + Send>, String> + Send>,
        width: usize,
        height: usize,
        pace: Option<Duration>,
        name: &str,
    ) -> Result<Stream, CameraError> {
        let opener: Opener = Box::new(move || {
            let input = open()?;
            Ok(Box::new(ByteProducer {
                input,
                pace,
                seq: 0,
                started: None,
            }) as Box<dyn Producer>)
        });
        Stream::spawn(opener, width, height, name, false)
    }

    fn spawn(
        open: Opener,
        width: usize,
        height: usize,
        name: &str,
        joined: bool,
    ) -> Result<Stream, CameraError> {
        let len = frame_bytes(width, height).map_err(|problem| CameraError::Source {
            source_name: name.into(),
            problem,
        })?;
        let buffers = Arc::new([
            Mutex::new(vec![0u8; len]),
            Mutex::new(vec![0u8; len]),
            Mutex::new(vec![0u8; len]),
        ]);
        let shared = Arc::new((
            Mutex::new(Shared {
                ready: None,
                held: 2,
                ended: None,
                dropped: 0,
            }),
            Condvar::new(),
        ));
        let stop = Arc::new(AtomicBool::new(false));
        let handle = {
            let (b, s, n, st) = (
                Arc::clone(&buffers),
                Arc::clone(&shared),
                name.to_string(),
                Arc::clone(&stop),
            );
            std::thread::Builder::new()
                .name("camera".into())
                .spawn(move || reader_loop(open, len, b, s, st, n))
                .map_err(|e| CameraError::Source {
                    source_name: name.into(),
                    problem: e.to_string(),
                })?
        };
        Ok(Stream {
            width,
            height,
            buffers,
            shared,
            current: vec![0u8; len],
            name: name.to_string(),
            stop,
            join: joined.then_some(handle),
        })
    }

    /// Open a raw stream at `path` (`-` for stdin), non-blocking, and take
    /// its type from the open handle. A regular file is paced at `fps`;
    /// anything else (a FIFO, a device) is waited on by the reader thread
    /// until a writer sends, so a FIFO that has no writer yet leaves the
    /// loop running (the guard sees no frame: `camera_stale`) and answering
    /// signals.
    pub fn open(path: &str, width: usize, height: usize, fps: f64) -> Result<Stream, CameraError> {
        let err = |problem: String| CameraError::Source {
            source_name: path.into(),
            problem,
        };
        if path == "-" {
            return Stream::new(Box::new(std::io::stdin()), width, height, None, "stdin");
        }
        // Opened non-blocking, so a FIFO cannot block here; the type comes
        // from the open handle (no window between a stat and the open).
        let file = {
            use std::os::unix::fs::OpenOptionsExt;
            std::fs::OpenOptions::new()
                .read(true)
                .custom_flags(libc::O_NONBLOCK | libc::O_CLOEXEC)
                .open(path)
                .map_err(|e| err(e.to_string()))?
        };
        let meta = file.metadata().map_err(|e| err(e.to_string()))?;
        if meta.is_dir() {
            return Err(err("is a directory".into()));
        }
        if meta.is_file() {
            // O_NONBLOCK does nothing to a regular file's reads.
            let fps = check_fps(fps).map_err(err)?;
            let pace = Some(Duration::from_secs_f64(1.0 / fps));
            return Stream::new(Box::new(file), width, height, pace, path);
        }
        // A FIFO or device: this handle is the reader from now on (a writer's
        // open succeeds at once). Until a writer comes it would read
        // end-of-file, so the reader thread first waits for data, then
        // reads blocking; the loop never waits on it.
        Stream::raw(
            Box::new(move || {
                crate::io::rt::wait_then_block(&file).map_err(|e| e.to_string())?;
                Ok(Box::new(file) as Box<dyn Read + Send>)
            }),
            width,
            height,
            None,
            path,
        )
    }

    /// Open a V4L2 capture device at `path`: `width × height` at `fps`, in
    /// `format` or else the first of [`PixelFormat::ALL`] it offers. What
    /// the device agreed to is logged; a size, format or rate it cannot
    /// give is refused here, at start, naming what it offers.
    pub fn v4l(
        path: &str,
        width: usize,
        height: usize,
        fps: f64,
        format: Option<PixelFormat>,
    ) -> Result<Stream, CameraError> {
        let err = |problem: String| CameraError::Source {
            source_name: path.into(),
            problem,
        };
        let formats: Vec<u32> = match format {
            Some(f) => f.fourccs().to_vec(),
            None => PixelFormat::ALL
                .iter()
                .flat_map(|f| f.fourccs().iter().copied())
                .collect(),
        };
        let side = |v: usize| u32::try_from(v).map_err(|_| err(format!("{v} pixels")));
        let req = v4l2::Request {
            width: side(width)?,
            height: side(height)?,
            fps: check_fps(fps).map_err(err)?,
            formats,
            buffers: 4,
        };
        let (device, got) = v4l2::Device::open(path, &req).map_err(err)?;
        let converter = pixels::Converter::new(&got.format).map_err(err)?;
        let encoding = match converter.format() {
            PixelFormat::Yuyv | PixelFormat::Uyvy => format!(
                ", {} {} range",
                converter.matrix().name,
                if converter.matrix().full_range() {
                    "full"
                } else {
                    "limited"
                }
            ),
            _ => String::new(),
        };
        match got.fps {
            Some(rate) if (rate - fps).abs() > 0.01 * fps => {
                log::warn!("camera {path}: asked for {fps} fps, the driver runs at {rate:.3}")
            }
            None => log::warn!("camera {path}: the driver does not set a frame rate"),
            _ => {}
        }
        log::info!(
            "camera {path}: {} {:?}, {}x{} {}{encoding}, stride {} bytes, {} buffers, {} fps, {} timestamps",
            got.driver,
            got.card,
            got.format.width,
            got.format.height,
            converter.format().name(),
            got.format.bytesperline,
            got.buffers,
            got.fps.map_or("?".to_string(), |r| format!("{r:.3}")),
            if got.monotonic {
                "driver (monotonic)"
            } else {
                "arrival"
            }
        );
        let producer = V4lProducer {
            device,
            converter,
            last: None,
            errors: 0,
        };
        Stream::spawn(
            Box::new(move || Ok(Box::new(producer) as Box<dyn Producer>)),
            width,
            height,
            path,
            true,
        )
    }
}

impl Drop for Stream {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.join.take() {
            let _ = h.join();
        }
    }
}

impl FrameSource for Stream {
    fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    fn next_frame(&mut self, timeout: Duration) -> Result<Option<CameraFrame<'_>>, CameraError> {
        let (lock, cv) = &*self.shared;
        let poisoned = || CameraError::Source {
            source_name: self.name.clone(),
            problem: "reader thread failed".into(),
        };
        let mut s = lock.lock().map_err(|_| poisoned())?;
        if s.ready.is_none() && s.ended.is_none() {
            s = cv.wait_timeout(s, timeout).map_err(|_| poisoned())?.0;
        }
        let Some((index, meta)) = s.ready.take() else {
            return match &s.ended {
                Some(e) => Err(e.clone()),
                None => Ok(None),
            };
        };
        s.held = index;
        drop(s);
        // Swap the frame out (the buffers trade places, no pixel is copied):
        // `current` is ours, and the reader gets our old buffer to refill.
        let mut buf = self.buffers[index].lock().map_err(|_| poisoned())?;
        std::mem::swap(&mut *buf, &mut self.current);
        drop(buf);
        Ok(Some(CameraFrame {
            rgb: &self.current,
            seq: meta.seq,
            captured: meta.captured,
        }))
    }

    fn dropped(&self) -> u64 {
        self.shared.0.lock().map_or(0, |s| s.dropped)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frames(w: usize, h: usize, n: usize) -> Vec<u8> {
        (0..n).flat_map(|i| vec![i as u8; w * h * 3]).collect()
    }

    #[test]
    fn raw_frames_arrive_whole_and_in_order() {
        let data = frames(4, 3, 5);
        let mut s = Stream::new(
            Box::new(std::io::Cursor::new(data)),
            4,
            3,
            Some(Duration::from_millis(5)),
            "test",
        )
        .unwrap();
        let mut seen = Vec::new();
        loop {
            match s.next_frame(Duration::from_millis(200)) {
                Ok(Some(f)) => {
                    // Whole: every byte from one frame, the frame its seq says.
                    assert!(f.rgb.iter().all(|&b| u64::from(b) == f.seq), "{}", f.seq);
                    seen.push(f.seq);
                }
                Ok(None) => continue,
                Err(CameraError::Closed(_)) => break,
                Err(e) => panic!("{e}"),
            }
        }
        // What the stream guarantees, not what an idle machine shows: the
        // stream is newest-wins, so a reader that is late (a loaded machine)
        // sees fewer frames, in order, each one counted as delivered or
        // dropped, and the last one always.
        assert!(seen.windows(2).all(|w| w[0] < w[1]), "{seen:?}");
        assert_eq!(
            seen.len() as u64 + s.dropped(),
            5,
            "{seen:?}, {} dropped",
            s.dropped()
        );
        assert_eq!(seen.last(), Some(&4), "{seen:?}");
    }

    #[test]
    fn a_fifo_writer_that_comes_right_after_the_open_delivers_every_frame() {
        use std::io::Write;
        let dir = tempfile::tempdir().unwrap();
        let fifo = dir.path().join("cam");
        let made = std::process::Command::new("mkfifo").arg(&fifo).status();
        assert!(made.unwrap().success());
        let mut s = Stream::open(fifo.to_str().unwrap(), 4, 3, 10.0).unwrap();
        // The writer opens at once (the simulator in HIL does): it must find
        // a reader and its frames must arrive, however the reader thread's
        // own open interleaves with it.
        let mut w = std::fs::OpenOptions::new().write(true).open(&fifo).unwrap();
        w.write_all(&frames(4, 3, 3)).unwrap();
        drop(w);
        let mut seen = Vec::new();
        // Bounded: a stream that never reports its end fails here, naming
        // what arrived, instead of hanging the suite (it hung once under
        // qemu-user in CI, reader thread blocked; not reproduced since).
        let deadline = std::time::Instant::now() + Duration::from_secs(30);
        loop {
            assert!(
                std::time::Instant::now() < deadline,
                "no end of stream after 30 s: frames {seen:?}, {} dropped",
                s.dropped()
            );
            match s.next_frame(Duration::from_millis(500)) {
                Ok(Some(f)) => seen.push(f.seq),
                Ok(None) => continue,
                Err(CameraError::Closed(_)) => break,
                Err(e) => panic!("{e}"),
            }
        }
        assert_eq!(seen.len(), 3 - s.dropped() as usize);
        assert_eq!(seen.last(), Some(&2));
    }

    #[test]
    fn the_newest_frame_wins_and_drops_are_counted() {
        let data = frames(4, 3, 20);
        // Unpaced: the reader runs ahead of a loop that sleeps.
        let mut s = Stream::new(Box::new(std::io::Cursor::new(data)), 4, 3, None, "test").unwrap();
        std::thread::sleep(Duration::from_millis(50));
        let f = s.next_frame(Duration::from_millis(100)).unwrap().unwrap();
        assert_eq!(f.seq, 19, "the newest");
        assert_eq!(f.rgb[0], 19);
        assert_eq!(s.dropped(), 19);
    }

    #[test]
    fn a_stream_cut_inside_a_frame_is_an_error() {
        let mut data = frames(4, 3, 2);
        data.truncate(4 * 3 * 3 + 10);
        let mut s = Stream::new(Box::new(std::io::Cursor::new(data)), 4, 3, None, "test").unwrap();
        let mut err = None;
        for _ in 0..50 {
            if let Err(e) = s.next_frame(Duration::from_millis(20)) {
                err = Some(e);
                break;
            }
        }
        let e = err.expect("an error").to_string();
        assert!(e.contains("cut short"), "{e}");
    }

    #[test]
    fn driver_sequence_gaps_count_the_frames_it_skipped() {
        assert_eq!(sequence_gap(None, 7), 0);
        assert_eq!(sequence_gap(Some(7), 8), 0);
        assert_eq!(sequence_gap(Some(7), 10), 2);
        assert_eq!(sequence_gap(Some(u32::MAX), 1), 1);
        // A driver that repeats a number or restarts its count lost nothing.
        assert_eq!(sequence_gap(Some(7), 7), 0);
        assert_eq!(sequence_gap(Some(100), 0), 0);
    }
}
