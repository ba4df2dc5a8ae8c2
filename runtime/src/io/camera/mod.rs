//! Camera frame sources for the live loop, behind one trait.
//!
//! Owns [`FrameSource`] and its implementations, one file each:
//! - [`Stream`] (`stream.rs`): frames a reader thread fills into three buffers allocated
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
//! - [`PngSequence`] (`png.rs`): a folder of PNGs or a CARLA100 episode's
//!   `CentralRGB_*.png`, at a given rate (PNG decoding allocates per frame:
//!   for tests and demos, not for the vehicle), decoded by [`RgbImage::load`],
//!   the runtime's one image reader.
//!
//! The source string (`--camera`, [`CameraSpec::parse`], `spec.rs`): `raw:PATH:WxH@FPS`
//! (PATH `-` is stdin), `v4l:DEVICE:WxH@FPS` or `v4l:DEVICE:WxH@FPS:FORMAT`
//! (FORMAT one of `rgb24`, `bgr24`, `yuyv`, `uyvy`, `mjpeg`; without it the
//! first of those the device offers), `png:DIR@FPS`, `episode:DIR` (the
//! episode's own rate); rates lie in [`FPS_RANGE`], sides in
//! 1..=[`MAX_SIDE`] (`crate::io::frame`). A FIFO is opened non-blocking and waited on by the
//! reader thread, never by the loop: one without a writer cannot block
//! start-up or shutdown. Nothing here runs on the tick but
//! [`FrameSource::next_frame`], which allocates nothing and waits at most
//! its timeout.

mod png;
mod spec;
mod stream;

use std::time::{Duration, Instant};

#[cfg(doc)]
use crate::io::frame::{FPS_RANGE, MAX_SIDE};

pub use png::{PNG_LIMIT, PngSequence, RgbImage};
pub use spec::CameraSpec;
pub use stream::Stream;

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

/// Open the source a `--camera` string names.
pub fn open(spec: &str) -> Result<Box<dyn FrameSource>, CameraError> {
    CameraSpec::parse(spec)?.open()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::frame::parse_size;
    use crate::io::pixels::PixelFormat;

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
