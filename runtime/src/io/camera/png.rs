//! [`PngSequence`]: PNG files at a fixed rate (a folder, or a CARLA100
//! episode's central camera), and [`RgbImage`], the runtime's one image
//! reader. PNG decoding allocates per frame: for tests and demos, not for
//! the vehicle.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use super::{CameraError, CameraFrame, FrameSource};
use crate::io::frame::{MAX_SIDE, check_fps};
use crate::model::preprocess::Frame;

/// The largest PNG file read.
pub const PNG_LIMIT: u64 = 64 * crate::files::MIB;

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
        let ep = crate::io::carla100::Episode::open(dir).map_err(|e| CameraError::Source {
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
