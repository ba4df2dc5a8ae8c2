//! [`CameraSpec`]: the `--camera` text, parsed and range-checked before
//! anything is opened, and opened into a [`FrameSource`].

use std::path::PathBuf;

use super::{CameraError, FrameSource, PngSequence, Stream};
use crate::io::frame::{check_fps, frame_bytes, parse_size};
use crate::io::pixels::PixelFormat;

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
