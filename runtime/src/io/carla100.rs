//! CARLA100 / NoCrash episodes on the vehicle side: the recorded drive that
//! `statedrive replay` feeds through the same RX path as the vehicle.
//!
//! Owns reading an episode folder (`CentralRGB_XXXXX.png`,
//! `measurements_XXXXX.json` numbered from 00000 without gaps, optional
//! `metadata.json` with `fps` in 0.1–1000 and `compact`, true for frames
//! already preprocessed to 200 × 88), with the exporter's rules
//! (`statedrive_export.episode`): `playerMeasurements.forwardSpeed` in m/s
//! within ±100, missing means 0; `directions` an integer 2–5 (0 reads as
//! follow lane); steer in [−1, 1], throttle and brake in [0, 1]; `stop_*`
//! are CARLA's speed factors in [0, 1] (1 = free). Each JSON file is a regular file of
//! at most 1 MiB ([`crate::files`]). Every error names the file and field,
//! with the range where a number is out of it.
//! Start-up I/O only; nothing here runs on the tick.

use std::path::{Path, PathBuf};

use serde_json::Value;

/// A malformed episode.
#[derive(Debug, thiserror::Error)]
pub enum EpisodeError {
    /// A file could not be read.
    #[error("{path}: cannot read: {source}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// A file is missing or a field is wrong.
    #[error("{path}: {problem}")]
    Field {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        problem: String,
    },
}

/// One recorded frame.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeFrame {
    /// Frame number.
    pub index: usize,
    /// The central camera image.
    pub image: PathBuf,
    /// Recorded steer.
    pub steer: f32,
    /// Recorded throttle.
    pub throttle: f32,
    /// Recorded brake.
    pub brake: f32,
    /// Forward speed, m/s.
    pub speed: f32,
    /// CARLA `directions` code (0 mapped to 2).
    pub directions: u8,
}

/// A validated episode.
#[derive(Debug, Clone)]
pub struct Episode {
    /// The folder.
    pub root: PathBuf,
    /// Frames per second (metadata `fps`, default 10).
    pub fps: f64,
    /// Whether the frames are the compact form (metadata `compact`, default
    /// false): already cropped and resized to the model's 200 × 88 by the
    /// bundle's preprocessing, so that only the scale is left to apply.
    pub compact: bool,
    /// Every frame, in order.
    pub frames: Vec<EpisodeFrame>,
}

fn number(d: &Value, key: &str, path: &Path, default: Option<f64>) -> Result<f64, EpisodeError> {
    let err = |problem: String| EpisodeError::Field {
        path: path.to_path_buf(),
        problem,
    };
    match d.get(key) {
        None => default.ok_or_else(|| err(format!("missing field '{key}'"))),
        Some(Value::Number(n)) => {
            let v = n.as_f64().unwrap_or(f64::NAN);
            if v.is_finite() {
                Ok(v)
            } else {
                Err(err(format!("field '{key}' is not finite")))
            }
        }
        Some(other) => Err(err(format!(
            "field '{key}' is not a number (a JSON {})",
            match other {
                Value::Null => "null",
                Value::Bool(_) => "boolean",
                Value::String(_) => "string",
                Value::Array(_) => "array",
                _ => "object",
            }
        ))),
    }
}

/// A number in `[lo, hi]` (the range is in the error).
fn ranged(
    d: &Value,
    key: &str,
    path: &Path,
    default: Option<f64>,
    (lo, hi): (f64, f64),
) -> Result<f64, EpisodeError> {
    let v = number(d, key, path, default)?;
    if (lo..=hi).contains(&v) {
        Ok(v)
    } else {
        Err(EpisodeError::Field {
            path: path.to_path_buf(),
            problem: format!("field '{key}' is {v:?}, outside [{lo}, {hi}]"),
        })
    }
}

/// The recorded speed's range, m/s (CARLA reports reversing as negative).
pub const SPEED_RANGE: (f64, f64) = (-100.0, 100.0);

/// The largest `metadata.json` or `measurements_*.json` read.
pub const JSON_LIMIT: u64 = crate::files::MIB;

fn read_json(path: &Path) -> Result<Value, EpisodeError> {
    let text = crate::files::read_to_string(path, JSON_LIMIT).map_err(|e| EpisodeError::Field {
        path: path.to_path_buf(),
        problem: e.problem(),
    })?;
    serde_json::from_str(&text).map_err(|e| EpisodeError::Field {
        path: path.to_path_buf(),
        problem: format!("not valid JSON ({e})"),
    })
}

impl Episode {
    /// Read and validate the episode in `root`.
    pub fn open(root: impl AsRef<Path>) -> Result<Episode, EpisodeError> {
        let root = root.as_ref().to_path_buf();
        let entries = std::fs::read_dir(&root).map_err(|source| EpisodeError::Io {
            path: root.clone(),
            source,
        })?;
        let mut last: Option<usize> = None;
        for e in entries.flatten() {
            let name = e.file_name();
            let name = name.to_string_lossy();
            let num = name
                .strip_prefix("measurements_")
                .and_then(|s| s.strip_suffix(".json"))
                .or_else(|| {
                    name.strip_prefix("CentralRGB_")
                        .and_then(|s| s.strip_suffix(".png"))
                });
            if let Some(n) = num
                .filter(|n| n.len() == 5 && n.bytes().all(|b| b.is_ascii_digit()))
                .and_then(|n| n.parse::<usize>().ok())
            {
                last = Some(last.map_or(n, |l: usize| l.max(n)));
            }
        }
        let Some(last) = last else {
            return Err(EpisodeError::Field {
                path: root,
                problem: "no measurements_XXXXX.json files".into(),
            });
        };
        let meta = root.join("metadata.json");
        let (fps, compact) = if meta.exists() {
            let v = read_json(&meta)?;
            if !v.is_object() {
                return Err(EpisodeError::Field {
                    path: meta,
                    problem: "the top level is not an object".into(),
                });
            }
            let (lo, hi) = (
                *crate::io::frame::FPS_RANGE.start(),
                *crate::io::frame::FPS_RANGE.end(),
            );
            let compact = match v.get("compact") {
                None => false,
                Some(Value::Bool(b)) => *b,
                Some(other) => {
                    return Err(EpisodeError::Field {
                        path: meta,
                        problem: format!("field 'compact' is {other}, not true or false"),
                    });
                }
            };
            (ranged(&v, "fps", &meta, Some(10.0), (lo, hi))?, compact)
        } else {
            (10.0, false)
        };
        let mut frames = Vec::with_capacity(last + 1);
        for i in 0..=last {
            let mpath = root.join(format!("measurements_{i:05}.json"));
            let image = root.join(format!("CentralRGB_{i:05}.png"));
            for p in [&mpath, &image] {
                if !p.is_file() {
                    return Err(EpisodeError::Field {
                        path: p.clone(),
                        problem: format!("missing (frame {i} of 0..{last})"),
                    });
                }
            }
            let d = read_json(&mpath)?;
            if !d.is_object() {
                return Err(EpisodeError::Field {
                    path: mpath,
                    problem: "the top level is not an object".into(),
                });
            }
            // CARLA's speed factors: read by the exporter (training), checked
            // here the same way so both sides take the same episodes.
            for key in ["stop_pedestrian", "stop_vehicle", "stop_traffic_lights"] {
                ranged(&d, key, &mpath, None, (0.0, 1.0))?;
            }
            // Missing means standing still; present, it must be an object
            // (`null` included in what is refused, as the exporter does).
            let player = d
                .get("playerMeasurements")
                .cloned()
                .unwrap_or_else(|| Value::Object(serde_json::Map::new()));
            let speed = match player {
                ref p @ Value::Object(_) => {
                    ranged(p, "forwardSpeed", &mpath, Some(0.0), SPEED_RANGE)?
                }
                _ => {
                    return Err(EpisodeError::Field {
                        path: mpath,
                        problem: "field 'playerMeasurements' is not an object".into(),
                    });
                }
            };
            let directions = number(&d, "directions", &mpath, None)?;
            // The fraction first: 0.5 must not truncate to 0 (follow lane).
            let code = match (directions.fract() == 0.0).then_some(directions as i64) {
                Some(0) => 2,
                Some(c @ 2..=5) => c as u8,
                _ => {
                    return Err(EpisodeError::Field {
                        path: mpath,
                        problem: format!("field 'directions' is {directions}, expected 2-5 (or 0)"),
                    });
                }
            };
            frames.push(EpisodeFrame {
                index: i,
                image,
                steer: ranged(&d, "steer", &mpath, None, (-1.0, 1.0))? as f32,
                throttle: ranged(&d, "throttle", &mpath, None, (0.0, 1.0))? as f32,
                brake: ranged(&d, "brake", &mpath, None, (0.0, 1.0))? as f32,
                speed: speed as f32,
                directions: code,
            });
        }
        Ok(Episode {
            root,
            fps,
            compact,
            frames,
        })
    }
}
