//! The closed-loop benchmark's episode folder as it is written: the CAN
//! log, the trace, the contact sheet, the recorded episode and
//! `score.json`. [`crate::world::results`] reads what this writes.
//!
//! Owns [`EpisodeWriter`], the [`Sink`] the benchmark drives each episode
//! into: `can.log` (every frame on the bus, both ways, candump format, on
//! the episode's clock from a fixed epoch, [`LOG_EPOCH_US`]),
//! `trace.jsonl` (one [`TraceRow`] per tick), `sheet.png` ([`SHEET`]: 12
//! camera frames, 200 × 150, evenly over the episode, row by row, from a
//! thumbnail a second), for a policy with attention maps `explain.png`
//! ([`EXPLAIN_SHEET`]: both stages' maps over a frame a second, evenly over
//! the episode, drawn by [`crate::explain`]) and, when recording,
//! `carla100/` (the drive as a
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

use crate::model::contract::Command;
use crate::model::policy::PolicyOutput;
use crate::world::benchmark::EpisodeSpec;
use crate::world::collect::{CollectError, Recorder};
use crate::world::drive::{CAMERA_HZ, Score, Shot, Sink, TraceRow};
use crate::world::results::{RECORDED, RunKey};

/// µs added to the episode's clock in the CAN log.
pub const LOG_EPOCH_US: u64 = 1_700_000_000_000_000;
/// Contact sheet: tiles, columns, tile size.
pub const SHEET: (usize, usize, u32, u32) = (12, 4, 200, 150);
/// The explanations' sheet: tiles (stage 1 beside stage 2, 800 × 300
/// each, text legible), columns, tile size.
pub const EXPLAIN_SHEET: (usize, usize, u32, u32) = (8, 2, 800, 300);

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
    /// Where the policy's input lies in the frame and whether it has its
    /// stop/go stage, when the agent has attention maps to draw.
    explain: Option<(crate::explain::View, bool)>,
    /// A camera frame waiting for its tick's explanation, with its time.
    pending: Option<(u64, Vec<u8>, usize, usize)>,
    explained: Kept,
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
        EpisodeWriter::create_explained(dir, record, progress, None)
    }

    /// [`EpisodeWriter::create`], and with `explain` (where the policy's
    /// input lies in the frame, and whether the model has its stop/go
    /// stage) also `explain.png`: [`EXPLAIN_SHEET`], the attention maps
    /// over camera frames evenly over the episode.
    pub fn create_explained(
        dir: &Path,
        record: bool,
        progress: Box<dyn FnMut() + Send>,
        explain: Option<(crate::explain::View, bool)>,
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
            explain,
            pending: None,
            explained: Kept::new(),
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
        let save = |sheet: image::RgbImage, name: &str| {
            let p = dir.join(name);
            sheet.save(&p).map_err(|e| WriteError::Io {
                path: p.clone(),
                problem: format!("cannot write: {e}"),
            })
        };
        save(contact_sheet(&self.thumbs, SHEET), "sheet.png")?;
        if self.explain.is_some() {
            save(
                contact_sheet(&self.explained.tiles, EXPLAIN_SHEET),
                "explain.png",
            )?;
        }
        Ok(())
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

    fn camera(&mut self, at_us: u64, shot: &Shot<'_>) {
        let frame = shot.frame;
        // The recorded episode's errors are the episode's (`finish` names the first).
        let recorded = match &mut self.record {
            Some(r) if self.error.is_none() => r
                .frame(shot.episode, shot.expert, &shot.applied, frame)
                .map_err(std::io::Error::other),
            _ => Ok(()),
        };
        self.keep(recorded);
        // With a policy's maps, the frame its tick will explain (at the
        // kept explanations' spacing, which doubles as they fill).
        if self.explain.is_some()
            && self
                .frames
                .is_multiple_of(CAMERA_HZ as u64 * self.explained.every)
        {
            self.pending = Some((
                at_us,
                frame.rgb.clone(),
                frame.width as usize,
                frame.height as usize,
            ));
        }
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

    fn explain(&mut self, at_us: u64, out: &PolicyOutput, command: Command) {
        // Only the tick that ran on the kept frame explains it.
        let (Some((view, two_stage)), Some((t, rgb, w, h))) = (self.explain, self.pending.take())
        else {
            return;
        };
        if t != at_us {
            return;
        }
        let pic = crate::explain::draw_both(&rgb, (w, h), &view, out, command, two_stage);
        if let Some(img) = image::RgbImage::from_raw(2 * w as u32, h as u32, pic) {
            let (_, _, tw, th) = EXPLAIN_SHEET;
            self.explained
                .push(image::imageops::thumbnail(&img, tw, th));
        }
    }
}

/// Tiles kept for a sheet, at most twice the sheet's: when full, every
/// other one goes and the spacing between the frames kept doubles, so a
/// long episode holds as little as a short one (and the sheet still spans
/// it evenly).
struct Kept {
    tiles: Vec<image::RgbImage>,
    /// Keep one tile every this many seconds.
    every: u64,
}

impl Kept {
    fn new() -> Kept {
        Kept {
            tiles: Vec::new(),
            every: 1,
        }
    }

    fn push(&mut self, tile: image::RgbImage) {
        self.tiles.push(tile);
        if self.tiles.len() >= 2 * EXPLAIN_SHEET.0 {
            let mut k = 0;
            self.tiles.retain(|_| {
                k += 1;
                k % 2 == 1
            });
            self.every *= 2;
        }
    }
}

/// `tiles` of `thumbs` evenly from the first to the last, `cols` a row,
/// each `w × h`, row by row (black where there are fewer).
fn contact_sheet(
    thumbs: &[image::RgbImage],
    (tiles, cols, w, h): (usize, usize, u32, u32),
) -> image::RgbImage {
    let n = thumbs.len();
    let rows = tiles.div_ceil(cols) as u32;
    let mut sheet = image::RgbImage::new(w * cols as u32, h * rows);
    for k in 0..tiles.min(n) {
        let i = if tiles.min(n) == 1 {
            0
        } else {
            k * (n - 1) / (tiles.min(n) - 1)
        };
        let (x, y) = ((k % cols) as u32 * w, (k / cols) as u32 * h);
        image::imageops::replace(&mut sheet, &thumbs[i], i64::from(x), i64::from(y));
    }
    sheet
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
