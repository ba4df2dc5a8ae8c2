//! The closed-loop benchmark's episode folder as it is written: the CAN
//! log, the trace, the contact sheet, the recorded episode and
//! `score.json`. [`crate::world::results`] reads what this writes.
//!
//! Owns [`EpisodeWriter`], the [`Sink`] the benchmark drives each episode
//! into: `can.log` (every frame on the bus, both ways, candump format, on
//! the episode's clock from a fixed epoch, [`LOG_EPOCH_US`]),
//! `trace.jsonl` (one [`TraceRow`] per tick), `sheet.png` ([`SHEET`]: 12
//! camera frames, 200 × 150, evenly over the episode, row by row, from a
//! thumbnail a second) and, when recording, `carla100/` (the drive as a
//! compact CARLA100 episode with the shadow expert's labels: DAgger's
//! data); and the two documents an episode ends with: `score.json`
//! ([`score_document`]) and the recorded episode's metadata
//! ([`recorded_meta`]). File I/O on every tick: a tool, not the vehicle's
//! loop. The first write error is kept and reported at [`EpisodeWriter::finish`];
//! nothing here panics.

use std::io::Write as _;
use std::path::{Path, PathBuf};

use serde_json::json;
use statedrive_can::candump;
use statedrive_can::frame::CanFrame;

use crate::world::benchmark::EpisodeSpec;
use crate::world::collect::{CollectError, Recorder};
use crate::world::drive::{CAMERA_HZ, Score, Shot, Sink, TraceRow};
use crate::world::results::{RECORDED, RunKey};

/// µs added to the episode's clock in the CAN log.
pub const LOG_EPOCH_US: u64 = 1_700_000_000_000_000;
/// Contact sheet: tiles, columns, tile size.
pub const SHEET: (usize, usize, u32, u32) = (12, 4, 200, 150);

/// An episode folder that could not be written.
#[derive(Debug, thiserror::Error)]
pub enum WriteError {
    /// A file.
    #[error("{}: {problem}", path.display())]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// What failed.
        problem: String,
    },
    /// The recorded episode.
    #[error(transparent)]
    Record(CollectError),
}

/// The episode's files as it runs: the CAN log, the trace, the contact
/// sheet's tiles and (with --record-data) the recorded episode.
pub struct EpisodeWriter {
    can: std::io::BufWriter<std::fs::File>,
    trace: std::io::BufWriter<std::fs::File>,
    line: String,
    thumbs: Vec<image::RgbImage>,
    frames: u64,
    error: Option<std::io::Error>,
    record: Option<Recorder>,
    progress: Box<dyn FnMut() + Send>,
}

impl EpisodeWriter {
    /// The writer of the episode folder `dir` (which exists): `can.log`
    /// and `trace.jsonl` now, with `record` the `carla100/` episode;
    /// `progress` is called on every camera frame.
    pub fn create(
        dir: &Path,
        record: bool,
        progress: Box<dyn FnMut() + Send>,
    ) -> Result<EpisodeWriter, WriteError> {
        let open = |name: &str| -> Result<std::io::BufWriter<std::fs::File>, WriteError> {
            let p = dir.join(name);
            std::fs::File::create(&p)
                .map(std::io::BufWriter::new)
                .map_err(|e| WriteError::Io {
                    path: p.clone(),
                    problem: format!("cannot create: {e}"),
                })
        };
        Ok(EpisodeWriter {
            can: open("can.log")?,
            trace: open("trace.jsonl")?,
            line: String::with_capacity(128),
            thumbs: Vec::new(),
            frames: 0,
            error: None,
            record: if record {
                Some(Recorder::create(&dir.join(RECORDED)).map_err(WriteError::Record)?)
            } else {
                None
            },
            progress,
        })
    }

    fn keep(&mut self, r: std::io::Result<()>) {
        if let Err(e) = r {
            self.error.get_or_insert(e);
        }
    }

    /// Flush the log and the trace, finish the recorded episode with its
    /// `meta` ([`recorded_meta`]) and write `sheet.png`: the first write
    /// error of the episode, if any, names the folder.
    pub fn finish(mut self, dir: &Path, meta: serde_json::Value) -> Result<(), WriteError> {
        let r = self.can.flush().and(self.trace.flush());
        self.keep(r);
        if let Some(e) = self.error {
            return Err(WriteError::Io {
                path: dir.to_path_buf(),
                problem: format!("write failed: {e}"),
            });
        }
        if let Some(r) = self.record.take() {
            r.finish(meta).map_err(WriteError::Record)?;
        }
        let (tiles, cols, w, h) = SHEET;
        let n = self.thumbs.len();
        let rows = tiles.div_ceil(cols) as u32;
        let mut sheet = image::RgbImage::new(w * cols as u32, h * rows);
        for k in 0..tiles.min(n) {
            // Evenly from the first to the last.
            let i = if tiles.min(n) == 1 {
                0
            } else {
                k * (n - 1) / (tiles.min(n) - 1)
            };
            let (x, y) = ((k % cols) as u32 * w, (k / cols) as u32 * h);
            image::imageops::replace(&mut sheet, &self.thumbs[i], i64::from(x), i64::from(y));
        }
        let p = dir.join("sheet.png");
        sheet.save(&p).map_err(|e| WriteError::Io {
            path: p.clone(),
            problem: format!("cannot write: {e}"),
        })
    }
}

impl Sink for EpisodeWriter {
    fn can(&mut self, at_us: u64, f: &CanFrame) {
        self.line.clear();
        let _ = candump::write_frame(&mut self.line, f, LOG_EPOCH_US + at_us, "world0");
        self.line.push('\n');
        let r = self.can.write_all(self.line.as_bytes());
        self.keep(r);
    }

    fn tick(&mut self, row: &TraceRow) {
        let r = serde_json::to_writer(&mut self.trace, row)
            .map_err(std::io::Error::other)
            .and_then(|()| self.trace.write_all(b"\n"));
        self.keep(r);
    }

    fn camera(&mut self, _at_us: u64, shot: &Shot<'_>) {
        let frame = shot.frame;
        // The recorded episode's errors are the episode's (`finish` names the first).
        let recorded = match &mut self.record {
            Some(r) if self.error.is_none() => r
                .frame(shot.episode, shot.expert, &shot.applied, frame)
                .map_err(std::io::Error::other),
            _ => Ok(()),
        };
        self.keep(recorded);
        // One thumbnail a second.
        if self.frames.is_multiple_of(CAMERA_HZ as u64)
            && let Some(img) =
                image::RgbImage::from_raw(frame.width, frame.height, frame.rgb.clone())
        {
            self.thumbs
                .push(image::imageops::thumbnail(&img, SHEET.2, SHEET.3));
        }
        self.frames += 1;
        (self.progress)();
    }
}

/// The recorded episode's metadata (`carla100/metadata.json`, beside what
/// the recorder writes itself): where the drive came from.
pub fn recorded_meta(spec: &EpisodeSpec, key: &RunKey, score: &Score) -> serde_json::Value {
    json!({
        "source": "closed-loop",
        "agent": key.agent,
        "bundle_sha256": key.bundle_sha256,
        "oracle": key.oracle,
        "episode": spec.id,
        "town": spec.condition.town.name(),
        "weather": spec.weather.id,
        "weather_name": spec.weather.name,
        "density": spec.task.name(),
        "seed": spec.seed,
        "outcome": score.outcome.name(),
        "route_length_m": score.route_m,
        "actuation": "runtime",
    })
}

/// `score.json`: the episode (condition, task, town, weather, route, seed),
/// its [`Score`], the wall time it took (`wall_s`, and ticks per wall
/// second) and the [`RunKey`]'s fields; `bundle` as given on the command
/// line, if any.
pub fn score_document(
    spec: &EpisodeSpec,
    key: &RunKey,
    score: &Score,
    wall_s: f64,
    bundle: Option<&str>,
) -> serde_json::Value {
    let mut doc = json!({
        "bundle": bundle,
        "episode": spec.id,
        "condition": spec.condition.name,
        "task": spec.task.name(),
        "town": spec.condition.town.name(),
        "weather": spec.weather.id,
        "weather_name": spec.weather.name,
        "route_index": spec.route_index,
        "seed": spec.seed,
        "score": score,
        "wall_s": wall_s,
        "ticks_per_wall_s": score.ticks as f64 / wall_s.max(1e-9),
    });
    if let Some(m) = doc.as_object_mut() {
        m.extend(key.to_json());
    }
    doc
}
