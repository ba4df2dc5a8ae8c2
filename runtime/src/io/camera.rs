//! Camera frame sources for the live loop, behind one trait.
//!
//! Owns [`FrameSource`] and its implementations:
//! - [`Stream`]: frames a reader thread fills into three buffers allocated
//!   at start; the newest complete frame wins (the loop takes it by
//!   swapping buffers, no pixel copied), frames overwritten before the loop
//!   took them are dropped and counted. Two producers feed it:
//!   - a byte stream of RGB24 frames of a given width and height from
//!     stdin, a FIFO or a file (`ffmpeg -f rawvideo -pix_fmt rgb24 -` or a
//!     GStreamer pipeline can feed it). A regular file is paced at the
//!     given frame rate; a pipe is paced by its writer. A stream that
//!     closes or ends inside a frame is an error the loop reports (a guard
//!     fault);
//!   - a V4L2 capture device ([`crate::io::v4l2`]), streaming through
//!     mapped buffers, each frame converted to RGB24 ([`crate::io::pixels`]:
//!     RGB24, BGR24, YUYV, UYVY, MJPEG) straight into the stream's buffer.
//!     Frames carry the driver's sequence number (its gaps are counted as
//!     drops, beside the overwritten ones) and its timestamp (when it is
//!     `CLOCK_MONOTONIC`, as [`CameraFrame::captured`]: the guard then ages
//!     the frame from its capture, not its arrival). A frame the driver
//!     flags as corrupted, or that does not convert, is skipped with a
//!     warning and counted as dropped; 30 in a row fail the camera.
//! - [`PngSequence`]: a folder of PNGs or a CARLA100 episode's
//!   `CentralRGB_*.png`, at a given rate (PNG decoding allocates per frame:
//!   for tests and demos, not for the vehicle), decoded by [`RgbImage::load`],
//!   the runtime's one image reader.
//!
//! The source string (`--camera`, [`CameraSpec::parse`]): `raw:PATH:WxH@FPS`
//! (PATH `-` is stdin), `v4l:DEVICE:WxH@FPS` or `v4l:DEVICE:WxH@FPS:FORMAT`
//! (FORMAT one of `rgb24`, `bgr24`, `yuyv`, `uyvy`, `mjpeg`; without it the
//! first of those the device offers), `png:DIR@FPS`, `episode:DIR` (the
//! episode's own rate); rates lie in [`FPS_RANGE`], sides in
//! 1..=[`MAX_SIDE`]. A FIFO is opened non-blocking and waited on by the
//! reader thread, never by the loop: one without a writer cannot block
//! start-up or shutdown. Nothing here runs on the tick but
//! [`FrameSource::next_frame`], which allocates nothing and waits at most
//! its timeout.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use crate::io::pixels::{self, PixelFormat};
use crate::io::v4l2;
use crate::model::preprocess::Frame;

/// A camera source that cannot be opened or that failed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CameraError {
    /// The `--camera` text is not a known source, or a number in it is out
    /// of range.
    #[error("--camera {spec:?}: {problem}")]
    Spec {
        /// The text.
        spec: String,
        /// What is wrong.
        problem: String,
    },
    /// The source cannot be opened or read.
    #[error("camera {source_name}: {problem}")]
    Source {
        /// The source.
        source_name: String,
        /// What happened.
        problem: String,
    },
    /// The stream closed (cleanly, between frames).
    #[error("camera {0}: the stream closed")]
    Closed(String),
}

/// One frame as the loop gets it.
#[derive(Debug, Clone, Copy)]
pub struct CameraFrame<'a> {
    /// RGB24 pixels, `width × height × 3`.
    pub rgb: &'a [u8],
    /// Sequence number of the frame in the source (gaps are drops).
    pub seq: u64,
    /// When the source captured it, where the source knows (a V4L2
    /// driver's timestamp); `None`: when it arrived is all there is.
    pub captured: Option<Instant>,
}

/// Where frames come from.
pub trait FrameSource {
    /// Width and height of every frame.
    fn size(&self) -> (usize, usize);
    /// The newest frame, waiting up to `timeout` for one; `Ok(None)` on timeout.
    fn next_frame(&mut self, timeout: Duration) -> Result<Option<CameraFrame<'_>>, CameraError>;
    /// Frames lost: overwritten by a newer one before the loop took them,
    /// and (V4L2) those the driver skipped or that could not be read.
    fn dropped(&self) -> u64;
}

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

/// PNG files at a fixed rate (a folder, or an episode's central camera).
pub struct PngSequence {
    paths: Vec<PathBuf>,
    period: Duration,
    width: usize,
    height: usize,
    next: usize,
    started: Option<Instant>,
    current: Vec<u8>,
}

/// An RGB24 image in memory, as a camera delivers one.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbImage {
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
    /// `width × height × 3` bytes, row by row.
    pub rgb: Vec<u8>,
}

impl RgbImage {
    /// Read an image file (PNG; any colour type is converted to RGB24). The
    /// one image decoder of the runtime: camera folders, episodes, replay
    /// and the command line all read frames through it.
    ///
    /// The file must be a regular file of at most [`PNG_LIMIT`] bytes, each
    /// side at most [`MAX_SIDE`] pixels (checked from the header, before
    /// decoding), and 8 bits per channel: gray, gray + alpha, RGB, RGBA or
    /// palette (alpha dropped). A 16-bit image is refused: converting it to
    /// 8 bits is a choice (scale or clip) the training side would have to
    /// make the same way, so neither side makes it.
    pub fn load(path: &Path) -> Result<RgbImage, CameraError> {
        use image::ImageDecoder;
        let fail = |problem: String| CameraError::Source {
            source_name: path.display().to_string(),
            problem,
        };
        let bytes = crate::files::read(path, PNG_LIMIT).map_err(|e| fail(e.problem()))?;
        let unreadable = |e: image::ImageError| fail(format!("not a readable image ({e})"));
        let mut limits = image::Limits::default();
        limits.max_image_width = Some(MAX_SIDE as u32);
        limits.max_image_height = Some(MAX_SIDE as u32);
        let mut reader = image::ImageReader::new(std::io::Cursor::new(bytes))
            .with_guessed_format()
            .map_err(|e| fail(format!("not a readable image ({e})")))?;
        reader.limits(limits);
        let decoder = reader.into_decoder().map_err(unreadable)?;
        let (w, h) = decoder.dimensions();
        let color = decoder.color_type();
        if color.bytes_per_pixel() / color.channel_count() != 1 {
            return Err(fail(format!(
                "a {w}x{h} image with {} bits per channel ({color:?}); only 8-bit gray, \
                 gray + alpha, RGB, RGBA and palette images are read",
                8 * color.bytes_per_pixel() / color.channel_count()
            )));
        }
        let img = image::DynamicImage::from_decoder(decoder)
            .map_err(unreadable)?
            .to_rgb8();
        Ok(RgbImage {
            width: img.width() as usize,
            height: img.height() as usize,
            rgb: img.into_raw(),
        })
    }

    /// The image as the policy takes a frame.
    pub fn frame(&self) -> Frame<'_> {
        Frame {
            width: self.width,
            height: self.height,
            rgb: &self.rgb,
        }
    }
}

impl PngSequence {
    /// Every `*.png` in `dir` (sorted by name) at `fps`.
    pub fn folder(dir: &Path, fps: f64) -> Result<PngSequence, CameraError> {
        let entries = std::fs::read_dir(dir).map_err(|e| CameraError::Source {
            source_name: dir.display().to_string(),
            problem: e.to_string(),
        })?;
        let mut paths: Vec<PathBuf> = entries
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.extension().is_some_and(|x| x.eq_ignore_ascii_case("png")))
            .collect();
        paths.sort();
        PngSequence::new(paths, fps, dir)
    }

    /// An episode's `CentralRGB_*.png` at the episode's rate.
    pub fn episode(dir: &Path) -> Result<PngSequence, CameraError> {
        let ep = crate::io::episode::Episode::open(dir).map_err(|e| CameraError::Source {
            source_name: dir.display().to_string(),
            problem: e.to_string(),
        })?;
        let fps = ep.fps;
        PngSequence::new(ep.frames.into_iter().map(|f| f.image).collect(), fps, dir)
    }

    fn new(paths: Vec<PathBuf>, fps: f64, dir: &Path) -> Result<PngSequence, CameraError> {
        let first = paths.first().ok_or_else(|| CameraError::Source {
            source_name: dir.display().to_string(),
            problem: "no PNG files".into(),
        })?;
        check_fps(fps).map_err(|problem| CameraError::Source {
            source_name: dir.display().to_string(),
            problem,
        })?;
        let RgbImage { width, height, .. } = RgbImage::load(first)?;
        Ok(PngSequence {
            paths,
            period: Duration::from_secs_f64(1.0 / fps),
            width,
            height,
            next: 0,
            started: None,
            current: vec![0u8; width * height * 3],
        })
    }
}

impl FrameSource for PngSequence {
    fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    fn next_frame(&mut self, timeout: Duration) -> Result<Option<CameraFrame<'_>>, CameraError> {
        if self.next >= self.paths.len() {
            return Err(CameraError::Closed(format!(
                "{} frames played",
                self.paths.len()
            )));
        }
        let started = *self.started.get_or_insert_with(Instant::now);
        let due = started + self.period * (self.next as u32);
        if let Some(wait) = due.checked_duration_since(Instant::now()) {
            if wait > timeout {
                std::thread::sleep(timeout);
                return Ok(None);
            }
            std::thread::sleep(wait);
        }
        let path = &self.paths[self.next];
        let img = RgbImage::load(path)?;
        if (img.width, img.height) != (self.width, self.height) {
            return Err(CameraError::Source {
                source_name: path.display().to_string(),
                problem: format!(
                    "{}x{}, the sequence is {}x{}",
                    img.width, img.height, self.width, self.height
                ),
            });
        }
        // The decoded image becomes the current frame as it is: no copy.
        self.current = img.rgb;
        let seq = self.next as u64;
        self.next += 1;
        Ok(Some(CameraFrame {
            rgb: &self.current,
            seq,
            captured: None,
        }))
    }

    fn dropped(&self) -> u64 {
        0
    }
}

/// A frame size written `WxH` (e.g. `320x240`).
pub fn parse_size(text: &str) -> Option<(usize, usize)> {
    let (w, h) = text.split_once('x')?;
    Some((w.parse().ok()?, h.parse().ok()?))
}

/// Frame rates a source may have, frames per second.
pub const FPS_RANGE: core::ops::RangeInclusive<f64> = 0.1..=1000.0;

/// The longest side of a frame or image, pixels.
pub const MAX_SIDE: usize = 8192;

/// The largest frame a camera stream holds, bytes of RGB (64 MiB: 4096 ×
/// 4096 fits, 8192 × 8192 does not). The stream keeps three of them.
pub const MAX_FRAME_BYTES: usize = 64 << 20;

/// The RGB bytes of a `width` × `height` frame, or why a camera cannot take
/// it: a side outside 1..=[`MAX_SIDE`], or more than [`MAX_FRAME_BYTES`].
pub fn frame_bytes(width: usize, height: usize) -> Result<usize, String> {
    let sides = 1..=MAX_SIDE;
    if !(sides.contains(&width) && sides.contains(&height)) {
        return Err(format!(
            "frame size {width}x{height}: each side must be 1 to {MAX_SIDE} pixels"
        ));
    }
    let bytes = width * height * 3;
    if bytes > MAX_FRAME_BYTES {
        return Err(format!(
            "frame size {width}x{height}: {bytes} bytes of RGB, more than the {MAX_FRAME_BYTES} (64 MiB) a camera frame may have"
        ));
    }
    Ok(bytes)
}

/// The largest PNG file read.
pub const PNG_LIMIT: u64 = 64 * crate::files::MIB;

/// A frame rate in [`FPS_RANGE`], or what is wrong with it.
pub fn check_fps(fps: f64) -> Result<f64, String> {
    if FPS_RANGE.contains(&fps) {
        Ok(fps)
    } else {
        Err(format!(
            "frame rate {fps:?} is outside [{}, {}] frames per second",
            FPS_RANGE.start(),
            FPS_RANGE.end()
        ))
    }
}

/// A `--camera` source, parsed and range-checked, not yet opened.
#[derive(Debug, Clone, PartialEq)]
pub enum CameraSpec {
    /// `raw:PATH:WxH@FPS`: RGB24 frames from a file, FIFO or stdin (`-`).
    Raw {
        /// The path, `-` for stdin.
        path: String,
        /// Frame width.
        width: usize,
        /// Frame height.
        height: usize,
        /// The rate a regular file is paced at.
        fps: f64,
    },
    /// `v4l:DEVICE:WxH@FPS[:FORMAT]`: a V4L2 capture device.
    V4l {
        /// The device node (`/dev/video0`).
        path: String,
        /// Frame width.
        width: usize,
        /// Frame height.
        height: usize,
        /// The rate asked of the driver.
        fps: f64,
        /// The pixel format to ask for; `None`: the first it offers.
        format: Option<PixelFormat>,
    },
    /// `png:DIR@FPS`: a folder of PNGs.
    Png {
        /// The folder.
        dir: PathBuf,
        /// The rate.
        fps: f64,
    },
    /// `episode:DIR`: an episode's central camera at its own rate.
    Episode {
        /// The episode folder.
        dir: PathBuf,
    },
}

impl CameraSpec {
    /// Parse a `--camera` string; every number is range-checked here, with
    /// the range in the error. Opens nothing.
    pub fn parse(spec: &str) -> Result<CameraSpec, CameraError> {
        let bad = |problem: String| CameraError::Spec {
            spec: spec.to_string(),
            problem,
        };
        let form = || {
            bad("expected raw:PATH:WxH@FPS, v4l:DEVICE:WxH@FPS[:FORMAT], png:DIR@FPS or episode:DIR"
                .into())
        };
        let fps = |text: &str| {
            let v: f64 = text
                .parse()
                .map_err(|_| bad(format!("frame rate {text:?} is not a number")))?;
            check_fps(v).map_err(bad)
        };
        let geometry = |size: &str| {
            let (width, height) =
                parse_size(size).ok_or_else(|| bad(format!("frame size {size:?} is not WxH")))?;
            frame_bytes(width, height).map_err(bad)?;
            Ok((width, height))
        };
        if let Some(rest) = spec.strip_prefix("raw:") {
            let (path, geom) = rest.rsplit_once(':').ok_or_else(form)?;
            let (size, rate) = geom.split_once('@').ok_or_else(form)?;
            let (width, height) = geometry(size)?;
            if path.is_empty() {
                return Err(bad("no path (use - for stdin)".into()));
            }
            return Ok(CameraSpec::Raw {
                path: path.to_string(),
                width,
                height,
                fps: fps(rate)?,
            });
        }
        if let Some(rest) = spec.strip_prefix("v4l:") {
            let (head, last) = rest.rsplit_once(':').ok_or_else(form)?;
            let (path, geom, format) = if last.contains('@') {
                (head, last, None)
            } else {
                let format = PixelFormat::parse(last).ok_or_else(|| {
                    let names: Vec<&str> = PixelFormat::ALL.iter().map(|f| f.name()).collect();
                    bad(format!(
                        "pixel format {last:?} is not one of {}",
                        names.join(", ")
                    ))
                })?;
                let (path, geom) = head.rsplit_once(':').ok_or_else(form)?;
                (path, geom, Some(format))
            };
            let (size, rate) = geom.split_once('@').ok_or_else(form)?;
            let (width, height) = geometry(size)?;
            if path.is_empty() {
                return Err(bad("no device (e.g. /dev/video0)".into()));
            }
            return Ok(CameraSpec::V4l {
                path: path.to_string(),
                width,
                height,
                fps: fps(rate)?,
                format,
            });
        }
        if let Some(rest) = spec.strip_prefix("png:") {
            let (dir, rate) = rest.rsplit_once('@').ok_or_else(form)?;
            return Ok(CameraSpec::Png {
                dir: PathBuf::from(dir),
                fps: fps(rate)?,
            });
        }
        if let Some(dir) = spec.strip_prefix("episode:") {
            return Ok(CameraSpec::Episode {
                dir: PathBuf::from(dir),
            });
        }
        Err(form())
    }

    /// Open the source.
    pub fn open(&self) -> Result<Box<dyn FrameSource>, CameraError> {
        Ok(match self {
            CameraSpec::Raw {
                path,
                width,
                height,
                fps,
            } => Box::new(Stream::open(path, *width, *height, *fps)?),
            CameraSpec::V4l {
                path,
                width,
                height,
                fps,
                format,
            } => Box::new(Stream::v4l(path, *width, *height, *fps, *format)?),
            CameraSpec::Png { dir, fps } => Box::new(PngSequence::folder(dir, *fps)?),
            CameraSpec::Episode { dir } => Box::new(PngSequence::episode(dir)?),
        })
    }
}

/// Open the source a `--camera` string names.
pub fn open(spec: &str) -> Result<Box<dyn FrameSource>, CameraError> {
    CameraSpec::parse(spec)?.open()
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

    #[test]
    fn bad_specs_are_named() {
        for spec in [
            "",
            "raw:-:800x600",
            "raw:-:800@10",
            "png:dir",
            "v4l:/dev/video0",
            "v4l:/dev/video0:320x240",
            "v4l:/dev/video0:320x240@10:nv12",
            "v4l::320x240@10",
            "raw:-:0x0@10",
        ] {
            assert!(open(spec).is_err(), "{spec}");
        }
        let e = open("v4l:/dev/video0:320x240@10:nv12")
            .err()
            .unwrap()
            .to_string();
        assert!(
            e.contains("\"nv12\" is not one of rgb24, bgr24, yuyv, uyvy, mjpeg"),
            "{e}"
        );
        assert_eq!(
            CameraSpec::parse("v4l:/dev/video2:640x360@30").unwrap(),
            CameraSpec::V4l {
                path: "/dev/video2".into(),
                width: 640,
                height: 360,
                fps: 30.0,
                format: None
            }
        );
        assert_eq!(
            CameraSpec::parse("v4l:/dev/video0:320x180@10:YUYV").unwrap(),
            CameraSpec::V4l {
                path: "/dev/video0".into(),
                width: 320,
                height: 180,
                fps: 10.0,
                format: Some(PixelFormat::Yuyv)
            }
        );
        // A missing device is refused at open, naming it.
        let e = open("v4l:/dev/video99:320x240@10")
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("/dev/video99"), "{e}");
        let e = open("png:/nonexistent@10").err().unwrap().to_string();
        assert!(e.contains("/nonexistent"), "{e}");
        assert_eq!(parse_size("320x240"), Some((320, 240)));
        for bad in ["320", "320x", "x240", "-1x2", "3.5x2"] {
            assert_eq!(parse_size(bad), None, "{bad}");
        }
    }
}
