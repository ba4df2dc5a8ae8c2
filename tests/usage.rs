//! One usage text: clap's help is the source, and the written command lines
//! are checked against it. Every `statedrive …` command line of
//! `docs/cli.md` names a subcommand the binary has and only flags that
//! subcommand takes, and together they name every flag of every
//! subcommand; the README's shorter list names only real subcommands and
//! flags. A flag added, renamed or removed in the code and not in the docs
//! fails here. (The training side's `statedrive-export` lines are checked
//! the same way by `export/tests/test_cli.py` against argparse.)
// Test code: a failed unwrap is a failed test (the library denies them).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod support;

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use support::statedrive;

/// A subcommand's path (`["world", "benchmark"]`) and the long flags its
/// help lists.
type Flags = BTreeMap<Vec<String>, BTreeSet<String>>;

fn help(path: &[String]) -> String {
    let o = statedrive().args(path).arg("--help").output().unwrap();
    assert!(o.status.success(), "statedrive {path:?} --help failed");
    String::from_utf8(o.stdout).unwrap()
}

/// The names listed under a help text's `Commands:`, and the long flags
/// under `Options:` (the first flag of each line: the help of one may name
/// another).
fn sections(text: &str) -> (Vec<String>, BTreeSet<String>) {
    let (mut commands, mut flags) = (Vec::new(), BTreeSet::new());
    let mut section = "";
    for line in text.lines() {
        if !line.starts_with(' ') {
            section = line.trim_end_matches(':');
            continue;
        }
        let words: Vec<&str> = line.split_whitespace().collect();
        match (section, words.first()) {
            ("Commands", Some(name)) if *name != "help" => commands.push((*name).to_string()),
            ("Options", Some(_)) => {
                if let Some(flag) = words.iter().find(|w| w.starts_with("--")) {
                    flags.insert(flag.trim_end_matches(',').to_string());
                }
            }
            _ => {}
        }
    }
    (commands, flags)
}

/// Every leaf subcommand of the binary with its flags.
fn clap_flags() -> Flags {
    let mut out = Flags::new();
    let mut todo = vec![Vec::<String>::new()];
    while let Some(path) = todo.pop() {
        let (commands, flags) = sections(&help(&path));
        if commands.is_empty() {
            out.insert(path, flags);
        } else {
            for c in commands {
                let mut p = path.clone();
                p.push(c);
                todo.push(p);
            }
        }
    }
    out
}

/// The `statedrive …` command lines of a Markdown file's indented blocks,
/// each joined with its continuation lines, comments (`# …`) dropped.
fn command_lines(markdown: &str) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    // Whether the last command line was the binary's (a continuation line
    // after a `statedrive-export …` line is the exporter's).
    let mut ours = false;
    for line in markdown.lines() {
        let Some(code) = line.strip_prefix("    ") else {
            ours = false;
            continue;
        };
        let code = code.split(" # ").next().unwrap_or("").trim_end();
        let start = code.trim_start();
        if code.starts_with("  ") && (start.starts_with('[') || start.starts_with("--")) {
            if let (true, Some(last)) = (ours, out.last_mut()) {
                last.push(' ');
                last.push_str(start);
            }
        } else if !start.is_empty() {
            ours = start.starts_with("statedrive ");
            if ours {
                out.push(start.to_string());
            }
        }
    }
    out
}

/// A command line's subcommand paths (`can check|decode` gives two) and its
/// long flags.
fn parse(line: &str) -> (Vec<Vec<String>>, BTreeSet<String>) {
    let words: Vec<&str> = line.split_whitespace().skip(1).collect();
    let mut paths = vec![Vec::new()];
    for w in &words {
        let name = |s: &str| !s.is_empty() && s.chars().all(|c| c.is_ascii_lowercase() || c == '-');
        if w.starts_with('-') || !w.split('|').all(name) {
            break;
        }
        paths = paths
            .iter()
            .flat_map(|p: &Vec<String>| {
                w.split('|').map(move |alt| {
                    let mut q = p.clone();
                    q.push(alt.to_string());
                    q
                })
            })
            .collect();
    }
    let flags = line
        .split(|c: char| !(c.is_ascii_alphanumeric() || c == '-'))
        .filter(|w| w.starts_with("--") && w.len() > 2)
        .map(str::to_string)
        .collect();
    (paths, flags)
}

fn read(rel: &str) -> String {
    std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(rel)).unwrap()
}

/// Checks `rel`'s command lines against the binary; with `complete`, also
/// that they name every flag of every subcommand.
fn check(rel: &str, clap: &Flags, complete: bool) {
    let global: BTreeSet<String> = ["--log-json", "--help", "--version"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    let mut seen = Flags::new();
    let mut errors = Vec::new();
    let lines = command_lines(&read(rel));
    assert!(!lines.is_empty(), "{rel}: no `statedrive …` command lines");
    for line in &lines {
        let (paths, flags) = parse(line);
        for path in paths {
            if path.is_empty() {
                for f in flags.difference(&global) {
                    errors.push(format!("`{line}`: {f} is not a global flag"));
                }
                continue;
            }
            let Some(known) = clap.get(&path) else {
                // A group (`world …`) names no flags of its own.
                let group = clap.keys().any(|k| k.starts_with(&path)) && flags.is_empty();
                if !group {
                    errors.push(format!("`{line}`: no subcommand `{}`", path.join(" ")));
                }
                continue;
            };
            for f in flags.difference(known) {
                if !global.contains(f) {
                    errors.push(format!(
                        "`{line}`: `statedrive {}` has no {f}",
                        path.join(" ")
                    ));
                }
            }
            seen.entry(path).or_default().extend(flags.iter().cloned());
        }
    }
    if complete {
        for (path, known) in clap {
            let doc = seen.get(path).cloned().unwrap_or_default();
            for f in known.difference(&doc) {
                if !global.contains(f) {
                    errors.push(format!("`statedrive {}` {f}: not in {rel}", path.join(" ")));
                }
            }
        }
    }
    assert!(errors.is_empty(), "{rel}:\n{}", errors.join("\n"));
}

#[test]
fn docs_cli_names_every_subcommand_and_flag_of_the_binary_and_nothing_else() {
    let clap = clap_flags();
    // The walk itself found the tree (a help format change would empty it).
    assert!(clap.len() >= 15, "{clap:?}");
    assert!(clap[&vec!["world".to_string(), "benchmark".to_string()]].contains("--record-data"));
    check("docs/cli.md", &clap, true);
}

#[test]
fn the_readme_names_only_real_subcommands_and_flags() {
    check("README.md", &clap_flags(), false);
}

#[test]
fn a_wrong_flag_or_subcommand_in_a_doc_line_is_found() {
    let clap = clap_flags();
    let (paths, flags) = parse("statedrive world benchmark --bundle DIR --out DIR [--jobs N]");
    assert_eq!(
        paths,
        vec![vec!["world".to_string(), "benchmark".to_string()]]
    );
    assert!(flags.is_subset(&clap[&paths[0]]));
    let (paths, _) = parse("statedrive can check|decode --dbc FILE");
    assert_eq!(paths.len(), 2);
    let (_, flags) = parse("statedrive replay --bundle DIR --episode DIR --no-such-flag");
    assert!(!flags.is_subset(&clap[&vec!["replay".to_string()]]));
}
