//! `statedrive world benchmark` and `world report` against damaged or
//! foreign episode folders: a resume counts only complete episodes of its
//! own run (the agent, the bundle's hash or the oracle, the suite, its seed,
//! the time limit); an incomplete folder is driven again; the report leaves
//! out, and names, what no episode could have written; agent names are
//! folder- and table-safe.

use std::path::{Path, PathBuf};

use crate::support::{scratch, statedrive};

const EP: &str = "training-empty-r00-w1";

fn bench(out: &Path, args: &[&str]) -> std::process::Output {
    statedrive()
        .args([
            "world",
            "benchmark",
            "--only",
            "training-empty-r00",
            "--out",
        ])
        .arg(out)
        .args(args)
        .output()
        .unwrap()
}

fn ok(out: &Path, args: &[&str]) -> (String, String) {
    let o = bench(out, args);
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(o.status.success(), "{args:?}: {err}");
    (String::from_utf8(o.stdout).unwrap(), err)
}

fn refused(out: &Path, args: &[&str], wants: &[&str]) {
    let o = bench(out, args);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{args:?} was not refused: {err}");
    let line = err
        .lines()
        .find(|l| l.starts_with("error: "))
        .unwrap_or_default();
    for w in wants {
        assert!(line.contains(w), "{w:?} not in {err}");
    }
}

fn report(out: &Path) -> (bool, String, String) {
    let o = statedrive()
        .args(["world", "report", "--out"])
        .arg(out)
        .output()
        .unwrap();
    (
        o.status.success(),
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

/// A fresh folder with one `still` episode, 5 s long.
fn driven(name: &str) -> PathBuf {
    let out = scratch().join(format!("bad-world-{name}"));
    let _ = std::fs::remove_dir_all(&out);
    ok(&out, &["--oracle", "still", "--time-limit", "5"]);
    out
}

fn edit_score(out: &Path, f: impl FnOnce(&mut serde_json::Value)) {
    let p = out.join("still").join(EP).join("score.json");
    let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(&p).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(&p, serde_json::to_string(&v).unwrap()).unwrap();
}

#[test]
fn a_resume_never_counts_another_runs_episodes() {
    let out = driven("key");
    let (_, err) = ok(&out, &["--oracle", "still", "--time-limit", "5"]);
    assert!(
        err.contains("0 episode(s) driven") && err.contains("(1 already there)"),
        "{err}"
    );
    refused(
        &out,
        &["--oracle", "still", "--time-limit", "5", "--seed", "2"],
        &[EP, "driven by another run", "seed 1; this run's is 2"],
    );
    refused(
        &out,
        &["--oracle", "still", "--time-limit", "6"],
        &["time limit 5 s; this run's is 6 s"],
    );
    refused(
        &out,
        &["--oracle", "kerb", "--name", "still", "--time-limit", "5"],
        &["oracle still; this run's is kerb"],
    );
    let bundle = crate::support::bundle().to_str().unwrap().to_string();
    refused(
        &out,
        &["--bundle", &bundle, "--name", "still", "--time-limit", "5"],
        &["oracle still; this run's is none"],
    );
}

#[test]
fn an_incomplete_episode_is_driven_again_and_left_out_of_the_report_by_name() {
    for (case, damage) in [
        ("empty-score", "score.json"),
        ("empty-trace", "trace.jsonl"),
        ("empty-can", "can.log"),
        ("no-sheet", "sheet.png"),
    ] {
        let out = driven(case);
        let f = out.join("still").join(EP).join(damage);
        if case == "no-sheet" {
            std::fs::remove_file(&f).unwrap();
        } else {
            std::fs::write(&f, b"").unwrap();
        }
        let (good, _, err) = report(&out);
        assert!(!good, "{case}: a report of nothing complete: {err}");
        assert!(
            err.contains(damage) && err.contains("not complete"),
            "{case}: {err}"
        );
        let (_, err) = ok(&out, &["--oracle", "still", "--time-limit", "5"]);
        assert!(
            err.contains("not complete") && err.contains("driving it again"),
            "{case}: {err}"
        );
        assert!(err.contains("1 episode(s) driven"), "{case}: {err}");
        let (good, stdout, err) = report(&out);
        assert!(
            good && stdout.contains("| still | Training conditions | 0 (1) |"),
            "{case}: {err}"
        );
    }
}

#[test]
fn a_score_no_episode_could_have_written_is_left_out_naming_what_is_wrong() {
    type Edit = fn(&mut serde_json::Value);
    let cases: [(&str, Edit, &str); 6] = [
        (
            "completion",
            |v| v["score"]["completion"] = (-50.0).into(),
            "`completion` is -50",
        ),
        (
            "red-lights",
            |v| v["score"]["red_lights"] = 4_294_967_294u64.into(),
            "`red_lights` is 4294967294",
        ),
        ("agent-pipe", |v| v["agent"] = "a|b".into(), "agent `a|b`"),
        (
            "task",
            |v| v["task"] = "rush-hour".into(),
            "task `rush-hour`",
        ),
        (
            "condition",
            |v| v["condition"] = "moon".into(),
            "condition `moon`",
        ),
        (
            "collision",
            |v| {
                v["score"]["outcome"] = "collision".into();
                v["score"]["collision"] = "meteor".into();
            },
            "collision kind `meteor`",
        ),
    ];
    for (case, edit, says) in cases {
        let out = driven(&format!("score-{case}"));
        edit_score(&out, edit);
        let (good, _, err) = report(&out);
        assert!(!good, "{case}: {err}");
        assert!(
            err.contains("not complete") && err.contains(says),
            "{case}: {says:?} not in {err}"
        );
    }
}

#[test]
fn agent_names_are_folder_and_table_safe() {
    let out = scratch().join("bad-world-names");
    for name in ["report.md", "a|b", "two\nlines", "../up", ".hidden", ""] {
        refused(
            &out,
            &["--oracle", "still", "--name", name],
            &["the agent's name"],
        );
        assert!(
            !out.join(name).exists() || name.is_empty() || name == "../up",
            "{name:?}"
        );
    }
    assert!(!out.join("report.md").is_dir());
}

/// What `world collect` draws for each episode of `seed`: its seed (the
/// metadata's `seeds_vehicles`) and its measurements files (the route,
/// the traffic, the labels; the frames differ anyway, the town's
/// buildings coming from the collection's seed).
fn collected(seed: u64, episodes: u32) -> Vec<(serde_json::Value, Vec<Vec<u8>>)> {
    let out = scratch().join(format!("bad-world-seed-{seed}"));
    let _ = std::fs::remove_dir_all(&out);
    let o = statedrive()
        .args(["world", "collect", "--town", "Town02", "--density", "empty"])
        .args(["--frames", "2", "--compact", "--seed", &seed.to_string()])
        .args(["--episodes", &episodes.to_string(), "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    (0..episodes)
        .map(|k| {
            let dir = out.join(format!("episode_{k:05}"));
            let meta: serde_json::Value =
                serde_json::from_slice(&std::fs::read(dir.join("metadata.json")).unwrap()).unwrap();
            let frames = (0..2)
                .map(|f| std::fs::read(dir.join(format!("measurements_{f:05}.json"))).unwrap())
                .collect();
            (meta["seeds_vehicles"].clone(), frames)
        })
        .collect()
}

#[test]
fn two_collections_of_distinct_seeds_share_no_episode() {
    // `seed ^ index << 20` made seed 1's episode 1 seed 1048577's episode 0:
    // the same episode seed, the same measurements byte for byte.
    let a = collected(1, 2);
    let b = collected(1 | (1 << 20), 2);
    for (i, x) in a.iter().enumerate() {
        for (j, y) in b.iter().enumerate() {
            assert!(
                x.0 != y.0,
                "seed 1's episode {i} has seed 1048577's episode {j}'s seed"
            );
            assert!(
                x.1 != y.1,
                "seed 1's episode {i} drives as seed 1048577's episode {j}"
            );
        }
    }
}
