//! CARLA100 / NoCrash episodes on the vehicle side: the recorded drive that
//! `statedrive replay` feeds through the same RX path as the vehicle.
//!
//! Owns reading an episode folder (`CentralRGB_XXXXX.png`,
//! `measurements_XXXXX.json` numbered from 00000 without gaps, optional
//! `metadata.json` with `fps`), with the exporter's rules
//! (`statedrive_export.episode`): `playerMeasurements.forwardSpeed` in m/s,
//! missing means 0; `directions` 2–5 (0 reads as follow lane); `stop_*` are
//! CARLA's speed factors (1 = free). Every error names the file and field.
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
        Some(other) => Err(err(format!("field '{key}' is not a number ({other})"))),
    }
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
                .filter(|n| n.len() == 5)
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
        let fps = if meta.is_file() {
            let text = std::fs::read_to_string(&meta).map_err(|source| EpisodeError::Io {
                path: meta.clone(),
                source,
            })?;
            let v: Value = serde_json::from_str(&text).map_err(|e| EpisodeError::Field {
                path: meta.clone(),
                problem: format!("not valid JSON ({e})"),
            })?;
            number(&v, "fps", &meta, Some(10.0))?
        } else {
            10.0
        };
        if fps <= 0.0 {
            return Err(EpisodeError::Field {
                path: meta,
                problem: "field 'fps' must be positive".into(),
            });
        }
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
            let text = std::fs::read_to_string(&mpath).map_err(|source| EpisodeError::Io {
                path: mpath.clone(),
                source,
            })?;
            let d: Value = serde_json::from_str(&text).map_err(|e| EpisodeError::Field {
                path: mpath.clone(),
                problem: format!("not valid JSON ({e})"),
            })?;
            let player = d.get("playerMeasurements").cloned().unwrap_or(Value::Null);
            let speed = match player {
                Value::Null => 0.0,
                ref p @ Value::Object(_) => number(p, "forwardSpeed", &mpath, Some(0.0))?,
                _ => {
                    return Err(EpisodeError::Field {
                        path: mpath,
                        problem: "field 'playerMeasurements' is not an object".into(),
                    });
                }
            };
            let directions = number(&d, "directions", &mpath, None)?;
            let code = match directions as i64 {
                0 => 2,
                c @ 2..=5 if directions.fract() == 0.0 => c as u8,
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
                steer: number(&d, "steer", &mpath, None)? as f32,
                throttle: number(&d, "throttle", &mpath, None)? as f32,
                brake: number(&d, "brake", &mpath, None)? as f32,
                speed: speed as f32,
                directions: code,
            });
        }
        Ok(Episode { root, fps, frames })
    }
}
