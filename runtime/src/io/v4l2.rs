//! A Video4Linux2 capture device, streaming through memory-mapped buffers.
//!
//! Owns the kernel interface and nothing above it: the ioctls (`QUERYCAP`,
//! `ENUM_FMT`, `S_FMT`, `S_PARM`, `REQBUFS`, `QUERYBUF`, `QBUF`, `DQBUF`,
//! `STREAMON`, `STREAMOFF`), their `#[repr(C)]` structures (the layout of
//! `linux/videodev2.h` for the target: `long`, pointers and `struct
//! timeval` take the target's sizes, checked at compile time for 64-bit
//! and 32-bit Linux) and the mapped buffers. [`Device::open`] negotiates a size, pixel format and
//! rate and refuses, naming what the device offers, when it cannot have
//! them; [`Device::dequeue`] waits (`poll`, bounded) for the next filled
//! buffer and lends it with the driver's sequence number and timestamp;
//! [`Device::requeue`] gives it back. Streaming stops and every mapping is
//! undone on drop. Converting pixels is [`crate::io::pixels`]'s job, and
//! the newest-frame hand-off to the loop is [`crate::io::camera`]'s.
//!
//! Written by hand on `libc` because the crates that wrap V4L2 either need
//! `bindgen` and libclang at build time (`v4l`) or do not expose the
//! buffer's timestamp and sequence (`linuxvideo`), and those two are what
//! the runtime needs (the frame's age, the drops). One of the three modules
//! allowed `unsafe`: every call's return value is checked, every structure
//! is zeroed before the kernel reads it, and a mapping is only read between
//! the `DQBUF` that lends it and the `QBUF` that returns it. Never panics;
//! allocates only in `open`.
#![allow(unsafe_code)]

use std::ffi::CString;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::time::Duration;

const BUF_TYPE_VIDEO_CAPTURE: u32 = 1;
const MEMORY_MMAP: u32 = 1;
const FIELD_NONE: u32 = 1;
const CAP_VIDEO_CAPTURE: u32 = 0x0000_0001;
const CAP_STREAMING: u32 = 0x0400_0000;
const CAP_DEVICE_CAPS: u32 = 0x8000_0000;
const CAP_TIMEPERFRAME: u32 = 0x1000;
const BUF_FLAG_ERROR: u32 = 0x0040;
const BUF_FLAG_TIMESTAMP_MASK: u32 = 0xe000;
const BUF_FLAG_TIMESTAMP_MONOTONIC: u32 = 0x2000;

/// A pixel format's four-character code, as `v4l2_fourcc` makes it.
pub const fn fourcc(code: &[u8; 4]) -> u32 {
    (code[0] as u32) | (code[1] as u32) << 8 | (code[2] as u32) << 16 | (code[3] as u32) << 24
}

/// A four-character code as text (`YUYV`), `?` for bytes that are not
/// printable.
pub fn fourcc_name(code: u32) -> String {
    code.to_le_bytes()
        .iter()
        .map(|&b| if b.is_ascii_graphic() { b as char } else { '?' })
        .collect()
}

#[repr(C)]
#[derive(Clone, Copy)]
struct Capability {
    driver: [u8; 16],
    card: [u8; 32],
    bus_info: [u8; 32],
    version: u32,
    capabilities: u32,
    device_caps: u32,
    reserved: [u32; 3],
}

#[repr(C)]
#[derive(Clone, Copy)]
struct FmtDesc {
    index: u32,
    kind: u32,
    flags: u32,
    description: [u8; 32],
    pixelformat: u32,
    mbus_code: u32,
    reserved: [u32; 3],
}

/// `struct v4l2_pix_format`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PixFormat {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// The four-character code.
    pub pixelformat: u32,
    /// `enum v4l2_field`.
    pub field: u32,
    /// Bytes from one row to the next (0 where unused).
    pub bytesperline: u32,
    /// Bytes of one image.
    pub sizeimage: u32,
    /// `enum v4l2_colorspace`.
    pub colorspace: u32,
    /// Driver-private.
    pub private: u32,
    /// `V4L2_PIX_FMT_FLAG_*`.
    pub flags: u32,
    /// `enum v4l2_ycbcr_encoding` (0: the colorspace's default).
    pub ycbcr_enc: u32,
    /// `enum v4l2_quantization` (0: the colorspace's default).
    pub quantization: u32,
    /// `enum v4l2_xfer_func`.
    pub xfer_func: u32,
}

/// `struct v4l2_format`: the type, then a 200-byte union aligned as a
/// pointer (`v4l2_window` in it holds pointers), so 8 bytes in on 64-bit
/// targets and 4 on 32-bit ones.
#[repr(C)]
#[derive(Clone, Copy)]
struct Format {
    kind: u32,
    fmt: FormatUnion,
}

#[repr(C)]
#[derive(Clone, Copy)]
struct FormatUnion {
    pix: PixFormat,
    rest: [u8; 200 - std::mem::size_of::<PixFormat>()],
    align: [usize; 0],
}

#[repr(C)]
#[derive(Clone, Copy)]
struct RequestBuffers {
    count: u32,
    kind: u32,
    memory: u32,
    capabilities: u32,
    flags: u8,
    reserved: [u8; 3],
}

#[repr(C)]
#[derive(Clone, Copy)]
struct Timecode {
    kind: u32,
    flags: u32,
    frames: u8,
    seconds: u8,
    minutes: u8,
    hours: u8,
    userbits: [u8; 4],
}

#[repr(C)]
#[derive(Clone, Copy)]
struct Buffer {
    index: u32,
    kind: u32,
    bytesused: u32,
    flags: u32,
    field: u32,
    timestamp: libc::timeval,
    timecode: Timecode,
    sequence: u32,
    memory: u32,
    /// The union `m` (an `unsigned long` wide): `offset` for MMAP is its
    /// first 4 bytes.
    m: libc::c_ulong,
    length: u32,
    reserved2: u32,
    request_fd: i32,
}

#[repr(C)]
#[derive(Clone, Copy)]
struct Fract {
    numerator: u32,
    denominator: u32,
}

#[repr(C)]
#[derive(Clone, Copy)]
struct CaptureParm {
    capability: u32,
    capturemode: u32,
    timeperframe: Fract,
    extendedmode: u32,
    readbuffers: u32,
    reserved: [u32; 4],
}

#[repr(C)]
#[derive(Clone, Copy)]
struct StreamParm {
    kind: u32,
    capture: CaptureParm,
    rest: [u8; 200 - std::mem::size_of::<CaptureParm>()],
}

// The kernel's sizes; the ioctl numbers encode them.
const _: () = assert!(std::mem::size_of::<Capability>() == 104);
const _: () = assert!(std::mem::size_of::<FmtDesc>() == 64);
const _: () = assert!(std::mem::size_of::<RequestBuffers>() == 20);
const _: () = assert!(std::mem::size_of::<StreamParm>() == 204);
#[cfg(target_pointer_width = "64")]
const _: () = {
    assert!(std::mem::size_of::<Format>() == 208);
    assert!(std::mem::size_of::<Buffer>() == 88);
    assert!(std::mem::offset_of!(Buffer, timestamp) == 24);
    assert!(std::mem::offset_of!(Buffer, sequence) == 56);
    assert!(std::mem::offset_of!(Buffer, m) == 64);
};
#[cfg(target_pointer_width = "32")]
const _: () = {
    assert!(std::mem::size_of::<Format>() == 204);
    assert!(std::mem::size_of::<Buffer>() == 68);
    assert!(std::mem::offset_of!(Buffer, timestamp) == 20);
    assert!(std::mem::offset_of!(Buffer, sequence) == 44);
    assert!(std::mem::offset_of!(Buffer, m) == 52);
};

/// `_IOC(dir, 'V', nr, size)` in the generic encoding x86_64 and aarch64 use.
const fn ioc(dir: u64, nr: u64, size: usize) -> u64 {
    (dir << 30) | ((size as u64) << 16) | ((b'V' as u64) << 8) | nr
}
const WRITE: u64 = 1;
const READ: u64 = 2;
const QUERYCAP: u64 = ioc(READ, 0, std::mem::size_of::<Capability>());
const ENUM_FMT: u64 = ioc(READ | WRITE, 2, std::mem::size_of::<FmtDesc>());
const S_FMT: u64 = ioc(READ | WRITE, 5, std::mem::size_of::<Format>());
const REQBUFS: u64 = ioc(READ | WRITE, 8, std::mem::size_of::<RequestBuffers>());
const QUERYBUF: u64 = ioc(READ | WRITE, 9, std::mem::size_of::<Buffer>());
const QBUF: u64 = ioc(READ | WRITE, 15, std::mem::size_of::<Buffer>());
const DQBUF: u64 = ioc(READ | WRITE, 17, std::mem::size_of::<Buffer>());
const STREAMON: u64 = ioc(WRITE, 18, std::mem::size_of::<i32>());
const STREAMOFF: u64 = ioc(WRITE, 19, std::mem::size_of::<i32>());
const G_PARM: u64 = ioc(READ | WRITE, 21, std::mem::size_of::<StreamParm>());
const S_PARM: u64 = ioc(READ | WRITE, 22, std::mem::size_of::<StreamParm>());

/// A zeroed structure for the kernel to fill.
fn zeroed<T: Copy>() -> T {
    // SAFETY: used only for the plain-integer repr(C) structures above,
    // for which all-zero bytes are a valid value.
    unsafe { std::mem::zeroed() }
}

/// One ioctl, retried on EINTR.
fn ioctl<T>(fd: i32, request: u64, arg: &mut T) -> std::io::Result<()> {
    loop {
        // SAFETY: `arg` is a live, exclusively borrowed structure of the
        // size `request` encodes (the constants above are built from it).
        let rc = unsafe { libc::ioctl(fd, request as _, arg as *mut T) };
        if rc >= 0 {
            return Ok(());
        }
        let e = std::io::Error::last_os_error();
        if e.kind() != std::io::ErrorKind::Interrupted {
            return Err(e);
        }
    }
}

fn text(bytes: &[u8]) -> String {
    let end = bytes.iter().position(|&b| b == 0).unwrap_or(bytes.len());
    String::from_utf8_lossy(&bytes[..end]).into_owned()
}

/// What was asked of a device.
#[derive(Debug, Clone, PartialEq)]
pub struct Request {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Frames per second.
    pub fps: f64,
    /// Pixel formats acceptable, best first (the first the device offers
    /// is taken).
    pub formats: Vec<u32>,
    /// Mapped buffers to stream through (the driver may give more).
    pub buffers: u32,
}

/// What the device agreed to.
#[derive(Debug, Clone, PartialEq)]
pub struct Negotiated {
    /// The driver's name (`vivid`, `uvcvideo`).
    pub driver: String,
    /// The device's name.
    pub card: String,
    /// The format, size and row stride in use.
    pub format: PixFormat,
    /// The frame rate the driver set, if it sets one.
    pub fps: Option<f64>,
    /// Buffers mapped.
    pub buffers: usize,
    /// Whether its timestamps are `CLOCK_MONOTONIC` (the kind the runtime
    /// can use for the frame's age).
    pub monotonic: bool,
}

/// A filled buffer, lent until [`Device::requeue`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Filled {
    /// Buffer index (give it back with [`Device::requeue`]).
    pub index: u32,
    /// Bytes of image data in it.
    pub bytes: usize,
    /// The driver's frame counter (gaps are frames the driver dropped).
    pub sequence: u32,
    /// The driver's timestamp, since its clock's epoch.
    pub timestamp: Duration,
    /// The driver marked the data as possibly corrupted.
    pub error: bool,
}

struct Mapping {
    ptr: *mut libc::c_void,
    len: usize,
}

/// A capture device, streaming.
pub struct Device {
    fd: OwnedFd,
    maps: Vec<Mapping>,
    path: String,
    /// The driver's timestamps are `CLOCK_MONOTONIC`.
    monotonic: bool,
}

// SAFETY: the mappings are plain memory owned by this value alone; moving
// it to the camera's reader thread moves that ownership.
unsafe impl Send for Device {}

impl Device {
    /// Open `path`, set the size, the first of `req.formats` the device
    /// offers and the rate, map the buffers, queue them and start
    /// streaming. Errors name the device and what it offers instead.
    pub fn open(path: &str, req: &Request) -> Result<(Device, Negotiated), String> {
        let c = CString::new(path).map_err(|_| "the path has a NUL byte".to_string())?;
        // SAFETY: a NUL-terminated path; the descriptor is owned below.
        let raw = unsafe {
            libc::open(
                c.as_ptr(),
                libc::O_RDWR | libc::O_NONBLOCK | libc::O_CLOEXEC,
            )
        };
        if raw < 0 {
            return Err(std::io::Error::last_os_error().to_string());
        }
        // SAFETY: `raw` is a descriptor just opened and owned by nobody else.
        let fd = unsafe { OwnedFd::from_raw_fd(raw) };
        let mut dev = Device {
            fd,
            maps: Vec::new(),
            path: path.to_string(),
            monotonic: false,
        };
        let negotiated = dev.start(req)?;
        Ok((dev, negotiated))
    }

    fn start(&mut self, req: &Request) -> Result<Negotiated, String> {
        let fd = self.fd.as_raw_fd();
        let mut cap: Capability = zeroed();
        ioctl(fd, QUERYCAP, &mut cap)
            .map_err(|e| format!("not a V4L2 device (VIDIOC_QUERYCAP: {e})"))?;
        let caps = if cap.capabilities & CAP_DEVICE_CAPS != 0 {
            cap.device_caps
        } else {
            cap.capabilities
        };
        let (driver, card) = (text(&cap.driver), text(&cap.card));
        if caps & CAP_VIDEO_CAPTURE == 0 {
            return Err(format!(
                "{driver} device {card:?} is not a single-planar video capture device \
                 (capabilities {caps:#010x}; a multi-planar, output or metadata node?)"
            ));
        }
        if caps & CAP_STREAMING == 0 {
            return Err(format!(
                "{driver} device {card:?} cannot stream (no V4L2_CAP_STREAMING)"
            ));
        }

        let offered = self.formats();
        let Some(&pixelformat) = req.formats.iter().find(|f| offered.contains(f)) else {
            let names = |v: &[u32]| {
                v.iter()
                    .map(|&f| fourcc_name(f))
                    .collect::<Vec<_>>()
                    .join(", ")
            };
            return Err(format!(
                "{driver} device {card:?} offers {}; none of {} that the runtime converts",
                if offered.is_empty() {
                    "no capture format".to_string()
                } else {
                    names(&offered)
                },
                names(&req.formats)
            ));
        };

        let mut fmt: Format = zeroed();
        fmt.kind = BUF_TYPE_VIDEO_CAPTURE;
        fmt.fmt.pix.width = req.width;
        fmt.fmt.pix.height = req.height;
        fmt.fmt.pix.pixelformat = pixelformat;
        fmt.fmt.pix.field = FIELD_NONE;
        ioctl(fd, S_FMT, &mut fmt).map_err(|e| {
            format!(
                "VIDIOC_S_FMT {}x{} {}: {e}",
                req.width,
                req.height,
                fourcc_name(pixelformat)
            )
        })?;
        let pix = fmt.fmt.pix;
        if (pix.width, pix.height) != (req.width, req.height) {
            return Err(format!(
                "{driver} device {card:?} gives {}x{} for {}x{} {}: ask for a size it has",
                pix.width,
                pix.height,
                req.width,
                req.height,
                fourcc_name(pixelformat)
            ));
        }
        if pix.pixelformat != pixelformat {
            return Err(format!(
                "{driver} device {card:?} gives {} when asked for {}",
                fourcc_name(pix.pixelformat),
                fourcc_name(pixelformat)
            ));
        }
        if pix.field != FIELD_NONE {
            return Err(format!(
                "{driver} device {card:?} gives interlaced frames (field {}); only progressive \
                 frames are read",
                pix.field
            ));
        }

        let fps = self.set_rate(req.fps)?;

        let mut rb: RequestBuffers = zeroed();
        rb.count = req.buffers;
        rb.kind = BUF_TYPE_VIDEO_CAPTURE;
        rb.memory = MEMORY_MMAP;
        ioctl(fd, REQBUFS, &mut rb).map_err(|e| format!("VIDIOC_REQBUFS {}: {e}", req.buffers))?;
        if rb.count < 2 {
            return Err(format!(
                "{driver} device {card:?} gives {} buffer(s); streaming needs 2 or more",
                rb.count
            ));
        }
        for index in 0..rb.count {
            let mut b = self.buffer(index);
            ioctl(fd, QUERYBUF, &mut b).map_err(|e| format!("VIDIOC_QUERYBUF {index}: {e}"))?;
            let len = b.length as usize;
            let offset = (b.m & 0xffff_ffff) as libc::off_t;
            // SAFETY: a shared read-only mapping of the buffer the driver
            // just described, at its offset and length; unmapped on drop.
            let ptr = unsafe {
                libc::mmap(
                    std::ptr::null_mut(),
                    len,
                    libc::PROT_READ,
                    libc::MAP_SHARED,
                    fd,
                    offset,
                )
            };
            if ptr == libc::MAP_FAILED {
                return Err(format!(
                    "mmap of buffer {index}: {}",
                    std::io::Error::last_os_error()
                ));
            }
            self.maps.push(Mapping { ptr, len });
            self.monotonic = b.flags & BUF_FLAG_TIMESTAMP_MASK == BUF_FLAG_TIMESTAMP_MONOTONIC;
        }
        for index in 0..rb.count {
            self.requeue(index)?;
        }
        let mut kind = BUF_TYPE_VIDEO_CAPTURE as i32;
        ioctl(fd, STREAMON, &mut kind).map_err(|e| format!("VIDIOC_STREAMON: {e}"))?;
        Ok(Negotiated {
            driver,
            card,
            format: pix,
            fps,
            buffers: self.maps.len(),
            monotonic: self.monotonic,
        })
    }

    /// The capture formats the device lists.
    fn formats(&self) -> Vec<u32> {
        let mut out = Vec::new();
        for index in 0..64 {
            let mut d: FmtDesc = zeroed();
            d.index = index;
            d.kind = BUF_TYPE_VIDEO_CAPTURE;
            if ioctl(self.fd.as_raw_fd(), ENUM_FMT, &mut d).is_err() {
                break;
            }
            out.push(d.pixelformat);
        }
        out
    }

    /// Ask for `fps`; the rate the driver set, or `None` where it sets
    /// none (a device without `V4L2_CAP_TIMEPERFRAME` runs at its own).
    fn set_rate(&self, fps: f64) -> Result<Option<f64>, String> {
        let fd = self.fd.as_raw_fd();
        let mut p: StreamParm = zeroed();
        p.kind = BUF_TYPE_VIDEO_CAPTURE;
        if ioctl(fd, G_PARM, &mut p).is_err() || p.capture.capability & CAP_TIMEPERFRAME == 0 {
            return Ok(None);
        }
        let mut p: StreamParm = zeroed();
        p.kind = BUF_TYPE_VIDEO_CAPTURE;
        // Time per frame as a fraction: 1000 / (1000 × fps).
        p.capture.timeperframe = Fract {
            numerator: 1000,
            denominator: (fps * 1000.0).round().clamp(1.0, u32::MAX as f64) as u32,
        };
        ioctl(fd, S_PARM, &mut p).map_err(|e| format!("VIDIOC_S_PARM {fps} fps: {e}"))?;
        let t = p.capture.timeperframe;
        Ok((t.numerator > 0).then(|| f64::from(t.denominator) / f64::from(t.numerator)))
    }

    fn buffer(&self, index: u32) -> Buffer {
        let mut b: Buffer = zeroed();
        b.index = index;
        b.kind = BUF_TYPE_VIDEO_CAPTURE;
        b.memory = MEMORY_MMAP;
        b
    }

    /// Wait up to `timeout` for a filled buffer: `Ok(None)` if none came.
    pub fn dequeue(&mut self, timeout: Duration) -> Result<Option<Filled>, String> {
        let fd = self.fd.as_raw_fd();
        let mut p = libc::pollfd {
            fd,
            events: libc::POLLIN,
            revents: 0,
        };
        let ms = timeout.as_millis().min(i32::MAX as u128) as i32;
        // SAFETY: one valid pollfd we own, for the length given.
        let rc = unsafe { libc::poll(&mut p, 1, ms) };
        if rc < 0 {
            let e = std::io::Error::last_os_error();
            return if e.kind() == std::io::ErrorKind::Interrupted {
                Ok(None)
            } else {
                Err(format!("poll: {e}"))
            };
        }
        if rc == 0 {
            return Ok(None);
        }
        if p.revents & (libc::POLLERR | libc::POLLHUP | libc::POLLNVAL) != 0
            && p.revents & libc::POLLIN == 0
        {
            return Err("the device stopped streaming (disconnected?)".into());
        }
        let mut b = self.buffer(0);
        match ioctl(fd, DQBUF, &mut b) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => return Ok(None),
            Err(e) => return Err(format!("VIDIOC_DQBUF: {e}")),
        }
        let Some(map) = self.maps.get(b.index as usize) else {
            return Err(format!(
                "the driver returned buffer {} of {}",
                b.index,
                self.maps.len()
            ));
        };
        let timestamp = since_epoch(&b.timestamp);
        Ok(Some(Filled {
            index: b.index,
            bytes: (b.bytesused as usize).min(map.len),
            sequence: b.sequence,
            timestamp,
            error: b.flags & BUF_FLAG_ERROR != 0,
        }))
    }

    /// The bytes of buffer `filled` (valid until it is requeued).
    pub fn data(&self, filled: &Filled) -> &[u8] {
        match self.maps.get(filled.index as usize) {
            // SAFETY: the mapping is live (unmapped only on drop), at least
            // `filled.bytes` long (clamped in `dequeue`), and the driver
            // does not write it while it is dequeued.
            Some(m) => unsafe { std::slice::from_raw_parts(m.ptr as *const u8, filled.bytes) },
            None => &[],
        }
    }

    /// Give buffer `index` back to the driver to fill.
    pub fn requeue(&mut self, index: u32) -> Result<(), String> {
        let mut b = self.buffer(index);
        ioctl(self.fd.as_raw_fd(), QBUF, &mut b).map_err(|e| format!("VIDIOC_QBUF {index}: {e}"))
    }

    /// The device's path.
    pub fn path(&self) -> &str {
        &self.path
    }

    /// Whether timestamps are `CLOCK_MONOTONIC`.
    pub fn monotonic(&self) -> bool {
        self.monotonic
    }
}

impl Drop for Device {
    fn drop(&mut self) {
        let mut kind = BUF_TYPE_VIDEO_CAPTURE as i32;
        let _ = ioctl(self.fd.as_raw_fd(), STREAMOFF, &mut kind);
        for m in self.maps.drain(..) {
            // SAFETY: a mapping made in `start` and not yet unmapped.
            unsafe {
                libc::munmap(m.ptr, m.len);
            }
        }
    }
}

/// A `struct timeval` (whose fields are 32 or 64 bits wide by target) as a
/// duration; a negative one as zero.
#[allow(clippy::useless_conversion)]
fn since_epoch(t: &libc::timeval) -> Duration {
    let (sec, usec) = (i64::from(t.tv_sec), i64::from(t.tv_usec));
    Duration::new(
        u64::try_from(sec).unwrap_or(0),
        u32::try_from(usec.clamp(0, 999_999)).unwrap_or(0) * 1000,
    )
}

/// `CLOCK_MONOTONIC` now, for turning a driver's timestamp into an age.
pub fn monotonic_now() -> Duration {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: a valid timespec to write; CLOCK_MONOTONIC always exists.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    if rc != 0 {
        return Duration::ZERO;
    }
    Duration::new(ts.tv_sec as u64, ts.tv_nsec as u32)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    #[cfg(target_pointer_width = "64")]
    fn ioctl_numbers_are_the_kernels() {
        // From linux/videodev2.h on x86_64 (`printf("%lx", VIDIOC_…)`).
        assert_eq!(QUERYCAP, 0x8068_5600);
        assert_eq!(ENUM_FMT, 0xc040_5602);
        assert_eq!(S_FMT, 0xc0d0_5605);
        assert_eq!(REQBUFS, 0xc014_5608);
        assert_eq!(QUERYBUF, 0xc058_5609);
        assert_eq!(QBUF, 0xc058_560f);
        assert_eq!(DQBUF, 0xc058_5611);
        assert_eq!(STREAMON, 0x4004_5612);
        assert_eq!(STREAMOFF, 0x4004_5613);
        assert_eq!(G_PARM, 0xc0cc_5615);
        assert_eq!(S_PARM, 0xc0cc_5616);
    }

    #[test]
    fn fourcc_codes_read_back() {
        assert_eq!(fourcc(b"YUYV"), 0x5659_5559);
        assert_eq!(fourcc_name(fourcc(b"MJPG")), "MJPG");
        assert_eq!(fourcc_name(0x0001_0203), "????");
    }

    #[test]
    fn a_file_that_is_not_a_device_is_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("f");
        std::fs::write(&p, b"x").unwrap();
        let req = Request {
            width: 320,
            height: 240,
            fps: 10.0,
            formats: vec![fourcc(b"YUYV")],
            buffers: 4,
        };
        let e = Device::open(p.to_str().unwrap(), &req).err().unwrap();
        assert!(e.contains("not a V4L2 device"), "{e}");
        let e = Device::open("/nonexistent/video9", &req).err().unwrap();
        assert!(e.contains("No such file"), "{e}");
    }
}
