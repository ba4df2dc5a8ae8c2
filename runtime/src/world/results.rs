//! The closed-loop benchmark's episode folders as files: what makes one
//! complete, whose run it was, and which agent names a folder may have.
//!
//! Owns the one "episode complete" predicate ([`read_episode`]) that the
//! benchmark's resume and `world report` share (the training side's readers
//! of `score.json` follow the same rule): `OUT/AGENT/EPISODE/` is complete
//! when its `score.json` is a regular file of at most [`SCORE_LIMIT`]
//! bytes, strict JSON, whose agent name is valid ([`check_name`]), whose
//! condition and task are the suite's, and whose [`Score`] passes
//! [`Score::check`]; and when `trace.jsonl`, `can.log` and `sheet.png` are
//! regular, non-empty files. Owns [`RunKey`]: what a complete episode was
//! driven with (the agent, the bundle's manifest hash or the oracle, the
//! suite, its seed, the time limit), so that a resume never counts another
//! run's episodes as its own. Start-up and report code: allocates and does
//! file I/O, never on a vehicle's tick; never panics.

use std::path::Path;

use serde_json::Value;

use crate::files;
use crate::world::benchmark::{CONDITIONS, Scored, TASKS};
use crate::world::drive::Score;

/// The largest `score.json` read.
pub const SCORE_LIMIT: u64 = 16 << 20;
/// The longest agent name.
pub const MAX_NAME: usize = 64;
/// The files of a complete episode folder besides `score.json`.
pub const OUTPUTS: [&str; 3] = ["trace.jsonl", "can.log", "sheet.png"];

/// Refuse an agent name that is not 1 to [`MAX_NAME`] ASCII letters,
/// digits, `-` and `_`: it names a folder beside `report.md` and a row of
/// Markdown tables, so `/`, `.`, `|`, spaces and newlines are out.
pub fn check_name(name: &str) -> Result<(), String> {
    if name.is_empty() || name.len() > MAX_NAME {
        return Err(format!(
            "`{}`: {} characters, expected 1 to {MAX_NAME}",
            name.escape_debug(),
            name.chars().count()
        ));
    }
    if let Some(c) = name
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || *c == '-' || *c == '_'))
    {
        return Err(format!(
            "`{}`: `{}` is not allowed (letters, digits, - and _ only: the name is a folder and a table row)",
            name.escape_debug(),
            c.escape_debug()
        ));
    }
    Ok(())
}

/// What a run drives with: an episode driven with another key is another
/// run's. Written into every `score.json` and compared on resume.
#[derive(Debug, Clone, PartialEq)]
pub struct RunKey {
    /// The agent's name (its folder).
    pub agent: String,
    /// The sha256 of the bundle's `manifest.json` (which holds every part's
    /// hash), for a bundle.
    pub bundle_sha256: Option<String>,
    /// The oracle's name, for an oracle.
    pub oracle: Option<String>,
    /// The suite's name.
    pub suite: String,
    /// The suite's seed.
    pub suite_seed: u64,
    /// `--time-limit`, s.
    pub time_limit_s: Option<f64>,
    /// `--record-data`: the drive is also written as a CARLA100 episode
    /// (`RECORDED/`, the shadow expert's labels), part of a complete
    /// episode.
    pub recorded: bool,
}

/// The subfolder of an episode where `--record-data` writes its drive as
/// a CARLA100 episode.
pub const RECORDED: &str = "carla100";

impl RunKey {
    /// The fields as `score.json` holds them.
    pub fn to_json(&self) -> serde_json::Map<String, Value> {
        let mut m = serde_json::Map::new();
        m.insert("agent".into(), Value::from(self.agent.clone()));
        m.insert(
            "bundle_sha256".into(),
            self.bundle_sha256.clone().map_or(Value::Null, Value::from),
        );
        m.insert(
            "oracle".into(),
            self.oracle.clone().map_or(Value::Null, Value::from),
        );
        m.insert("suite".into(), Value::from(self.suite.clone()));
        m.insert("suite_seed".into(), Value::from(self.suite_seed));
        m.insert(
            "time_limit_s".into(),
            self.time_limit_s.map_or(Value::Null, Value::from),
        );
        m.insert("recorded".into(), Value::from(self.recorded));
        m
    }

    fn from_json(v: &Value) -> Result<RunKey, String> {
        let text = |k: &str| -> Result<Option<String>, String> {
            match v.get(k) {
                None | Some(Value::Null) => Ok(None),
                Some(Value::String(s)) => Ok(Some(s.clone())),
                Some(other) => Err(format!("`{k}` is {other}, expected a string")),
            }
        };
        Ok(RunKey {
            agent: text("agent")?.ok_or("no `agent`")?,
            bundle_sha256: text("bundle_sha256")?,
            oracle: text("oracle")?,
            suite: text("suite")?.ok_or("no `suite`")?,
            suite_seed: v
                .get("suite_seed")
                .and_then(Value::as_u64)
                .ok_or("no `suite_seed` (an unsigned integer)")?,
            time_limit_s: match v.get("time_limit_s") {
                None | Some(Value::Null) => None,
                Some(t) => Some(
                    t.as_f64()
                        .filter(|t| t.is_finite())
                        .ok_or("`time_limit_s` is not a number")?,
                ),
            },
            recorded: match v.get("recorded") {
                None => false,
                Some(r) => r.as_bool().ok_or("`recorded` is not true or false")?,
            },
        })
    }

    /// The first field where `other` (an episode already there) differs from
    /// this run's: `(field, theirs, ours)`.
    pub fn differs(&self, other: &RunKey) -> Option<(&'static str, String, String)> {
        let show = |o: &Option<String>| o.clone().unwrap_or_else(|| "none".into());
        let limit = |t: Option<f64>| t.map_or_else(|| "none".into(), |t| format!("{t} s"));
        if self.oracle != other.oracle {
            return Some(("oracle", show(&other.oracle), show(&self.oracle)));
        }
        if self.bundle_sha256 != other.bundle_sha256 {
            return Some((
                "bundle (manifest sha256)",
                show(&other.bundle_sha256),
                show(&self.bundle_sha256),
            ));
        }
        if self.suite != other.suite {
            return Some(("suite", other.suite.clone(), self.suite.clone()));
        }
        if self.suite_seed != other.suite_seed {
            return Some((
                "seed",
                other.suite_seed.to_string(),
                self.suite_seed.to_string(),
            ));
        }
        if self.time_limit_s != other.time_limit_s {
            return Some((
                "time limit",
                limit(other.time_limit_s),
                limit(self.time_limit_s),
            ));
        }
        if self.recorded != other.recorded {
            let said = |r: bool| if r { "recorded" } else { "not recorded" }.to_string();
            return Some(("--record-data", said(other.recorded), said(self.recorded)));
        }
        None
    }
}

/// A complete episode folder's score and key, or why it is not complete.
pub fn read_episode(dir: &Path) -> Result<(Scored, RunKey), String> {
    let path = dir.join("score.json");
    let text = files::read_to_string(&path, SCORE_LIMIT).map_err(|e| e.to_string())?;
    let doc: Value =
        serde_json::from_str(&text).map_err(|e| format!("{}: not JSON ({e})", path.display()))?;
    let bad = |why: String| format!("{}: {why}", path.display());
    let key = RunKey::from_json(&doc).map_err(bad)?;
    check_name(&key.agent).map_err(|e| bad(format!("agent {e}")))?;
    let field = |k: &str| -> Result<String, String> {
        doc.get(k)
            .and_then(Value::as_str)
            .map(str::to_string)
            .ok_or_else(|| bad(format!("no `{k}`")))
    };
    let condition = field("condition")?;
    if !CONDITIONS.iter().any(|c| c.name == condition) {
        return Err(bad(format!(
            "condition `{}` is not one of the suite's",
            condition.escape_debug()
        )));
    }
    let task = field("task")?;
    if !TASKS.iter().any(|t| t.name() == task) {
        return Err(bad(format!(
            "task `{}` is not one of the suite's",
            task.escape_debug()
        )));
    }
    let score: Score = serde_json::from_value(doc.get("score").cloned().unwrap_or_default())
        .map_err(|e| bad(format!("`score` is not a score ({e})")))?;
    score.check().map_err(|e| bad(format!("score: {e}")))?;
    let wall_s = match doc.get("wall_s") {
        None => 0.0,
        Some(w) => w
            .as_f64()
            .filter(|w| w.is_finite() && (0.0..=1e7).contains(w))
            .ok_or_else(|| bad("`wall_s` is not a number of seconds in 0..1e7".into()))?,
    };
    let recorded = key.recorded.then(|| format!("{RECORDED}/metadata.json"));
    for name in OUTPUTS.iter().copied().chain(recorded.as_deref()) {
        let p = dir.join(name);
        match std::fs::symlink_metadata(&p) {
            Ok(m) if m.is_file() && m.len() > 0 => {}
            Ok(m) if m.is_file() => return Err(format!("{}: empty", p.display())),
            Ok(_) => return Err(format!("{}: not a regular file", p.display())),
            Err(_) => return Err(format!("{}: missing", p.display())),
        }
    }
    Ok((
        Scored {
            agent: key.agent.clone(),
            condition,
            task,
            score,
            wall_s,
        },
        key,
    ))
}

/// Every folder below `out` that is not hidden (a hidden one is an episode
/// or an agent being written), sorted.
pub fn visible_dirs(out: &Path) -> Result<Vec<std::path::PathBuf>, String> {
    let entries =
        std::fs::read_dir(out).map_err(|e| format!("{}: cannot read ({e})", out.display()))?;
    let mut dirs: Vec<std::path::PathBuf> = entries
        .filter_map(|e| e.ok())
        .filter(|e| !e.file_name().to_string_lossy().starts_with('.'))
        .filter(|e| e.file_type().is_ok_and(|t| t.is_dir()))
        .map(|e| e.path())
        .collect();
    dirs.sort();
    Ok(dirs)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_folder_and_table_safe() {
        for ok in ["expert", "reference", "v2-epoch_3", "a"] {
            assert!(check_name(ok).is_ok(), "{ok}");
        }
        for bad in [
            "",
            "report.md",
            "a|b",
            "two\nlines",
            "../x",
            ".hidden",
            "a b",
            "é",
        ] {
            assert!(check_name(bad).is_err(), "{bad:?}");
        }
        assert!(check_name(&"x".repeat(MAX_NAME + 1)).is_err());
    }

    #[test]
    fn a_key_names_the_first_field_that_differs() {
        let ours = RunKey {
            agent: "m".into(),
            bundle_sha256: Some("aa".into()),
            oracle: None,
            suite: "nocrash-small".into(),
            suite_seed: 1,
            time_limit_s: None,
            recorded: false,
        };
        assert_eq!(ours.differs(&ours.clone()), None);
        let theirs = RunKey {
            suite_seed: 2,
            ..ours.clone()
        };
        assert_eq!(
            ours.differs(&theirs),
            Some(("seed", "2".into(), "1".into()))
        );
        let expert = RunKey {
            bundle_sha256: None,
            oracle: Some("expert".into()),
            ..ours.clone()
        };
        assert_eq!(ours.differs(&expert).map(|d| d.0), Some("oracle"));
        let limited = RunKey {
            time_limit_s: Some(20.0),
            ..ours.clone()
        };
        assert_eq!(ours.differs(&limited).map(|d| d.0), Some("time limit"));
        let recorded = RunKey {
            recorded: true,
            ..ours.clone()
        };
        assert_eq!(
            ours.differs(&recorded),
            Some(("--record-data", "recorded".into(), "not recorded".into()))
        );
        // A score written before `recorded` existed was not recorded.
        let mut old = ours.to_json();
        old.remove("recorded");
        assert_eq!(RunKey::from_json(&Value::Object(old)).unwrap(), ours);
        // What is written is what is read.
        let back = RunKey::from_json(&Value::Object(ours.to_json())).unwrap();
        assert_eq!(back, ours);
    }
}
