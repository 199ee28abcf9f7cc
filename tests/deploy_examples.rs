//! The deployment examples against what they deploy: `examples/stu-hil.service` names only
//! flags `stu-hil run` has, its paths match `examples/uart-tracker.toml` and its state
//! directory, and `systemd-analyze verify` accepts it (a missing systemd-analyze skips, and
//! fails under CI); `examples/grafana-dashboard.json` queries only metrics the endpoint serves,
//! and the metrics table of docs/running.md documents every one of them.

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

mod skip_support;

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::Command;
use stu_hil::config::ConfigFile;
use stu_hil::daemon::metrics::{render, Metrics};

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

fn unit() -> String {
    std::fs::read_to_string(Path::new(ROOT).join("examples/stu-hil.service")).unwrap()
}

/// Values of `key=` lines of the unit.
fn values(unit: &str, key: &str) -> Vec<String> {
    unit.lines()
        .filter_map(|l| l.strip_prefix(&format!("{key}=")))
        .map(str::to_string)
        .collect()
}

#[test]
fn systemd_unit_flags_and_paths_match_the_binary_and_the_example_config() {
    let unit = unit();
    let exec = values(&unit, "ExecStart");
    assert_eq!(exec.len(), 1);
    let words: Vec<&str> = exec[0].split_whitespace().collect();
    assert!(
        words[0].ends_with("/stu-hil") && words[1] == "run",
        "{words:?}"
    );
    let help = Command::new(env!("CARGO_BIN_EXE_stu-hil"))
        .args(["run", "--help"])
        .output()
        .unwrap();
    let help = String::from_utf8_lossy(&help.stdout);
    for flag in words.iter().filter(|w| w.starts_with("--")) {
        assert!(
            help.contains(&format!("{flag} ")),
            "stu-hil run has no {flag}"
        );
    }
    let config = words
        .iter()
        .position(|w| *w == "--config")
        .map(|i| PathBuf::from(words[i + 1]))
        .expect("--config");
    let example = Path::new(ROOT)
        .join("examples")
        .join(config.file_name().unwrap());
    let settings = ConfigFile::read(&example).unwrap().validate().unwrap();

    assert_eq!(values(&unit, "Restart"), ["on-failure"]);
    assert_eq!(values(&unit, "KillSignal"), ["SIGTERM"]);
    let state: Vec<PathBuf> = values(&unit, "StateDirectory")
        .iter()
        .flat_map(|v| {
            v.split_whitespace()
                .map(|d| Path::new("/var/lib").join(d))
                .collect::<Vec<_>>()
        })
        .collect();
    let work = PathBuf::from(&values(&unit, "WorkingDirectory")[0]);
    assert_eq!(
        work, state[0],
        "the working directory is the state directory"
    );
    // The example's relative checkpoint and log paths land in state directories systemd creates.
    let checkpoint = work.join(settings.checkpoint.expect("checkpoint.path"));
    let checkpoint_dir = checkpoint.parent().unwrap().to_path_buf();
    assert!(
        state.contains(&checkpoint_dir),
        "{checkpoint:?} not in {state:?}"
    );
    let log_dir = work.join(settings.log_dir.expect("output.log_dir"));
    assert!(state.contains(&log_dir), "{log_dir:?} not in {state:?}");

    match Command::new("systemd-analyze").arg("--version").output() {
        Ok(o) if o.status.success() => {
            let dir = std::env::temp_dir().join(format!("stu-hil-unit-{}", std::process::id()));
            std::fs::create_dir_all(&dir).unwrap();
            let copy = dir.join("stu-hil.service");
            std::fs::write(&copy, unit.replace(words[0], env!("CARGO_BIN_EXE_stu-hil"))).unwrap();
            let out = Command::new("systemd-analyze")
                .arg("verify")
                .arg(&copy)
                .output()
                .unwrap();
            let _ = std::fs::remove_dir_all(&dir);
            assert!(
                out.status.success() && out.stderr.is_empty(),
                "systemd-analyze verify: {}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
        _ => skip_support::missing(
            "deploy_examples: systemd-analyze verify of the unit",
            "systemd-analyze is not installed (Debian package systemd)",
        ),
    }
}

/// Every metric name the endpoint serves (labelled families with a sample label each; the
/// lattice age, which the daemon always has, given).
fn served() -> BTreeSet<String> {
    let text = render(&Metrics {
        lattice_age_s: Some(1.0),
        bad_frames: vec![("bad_crc", 1)],
        stars_dropped: vec![("gated", 1)],
        telecommands: vec![("accepted", 1)],
        ..Metrics::default()
    });
    text.lines()
        .filter_map(|l| l.strip_prefix("# TYPE "))
        .map(|l| l.split_whitespace().next().unwrap().to_string())
        .collect()
}

fn metric_names(text: &str) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    let mut rest = text;
    while let Some(i) = rest.find("stu_hil_") {
        let name: String = rest[i..]
            .chars()
            .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
            .collect();
        rest = &rest[i + name.len()..];
        out.insert(name);
    }
    out
}

#[test]
fn grafana_queries_name_only_served_metrics_and_the_docs_document_them_all() {
    let served = served();
    assert!(served.len() >= 13, "{served:?}");
    let text =
        std::fs::read_to_string(Path::new(ROOT).join("examples/grafana-dashboard.json")).unwrap();
    let dashboard: serde_json::Value = serde_json::from_str(&text).unwrap();
    let mut queried = BTreeSet::new();
    for panel in dashboard["panels"].as_array().unwrap() {
        for target in panel["targets"].as_array().unwrap() {
            let expr = target["expr"].as_str().unwrap();
            let names = metric_names(expr);
            assert!(!names.is_empty(), "{expr} queries no stu-hil metric");
            for n in &names {
                assert!(served.contains(n), "{expr}: {n} is not served ({served:?})");
            }
            queried.extend(names);
        }
    }
    assert_eq!(queried, served, "the dashboard shows every metric");
    let docs = std::fs::read_to_string(Path::new(ROOT).join("docs/running.md")).unwrap();
    for n in &served {
        assert!(
            docs.contains(&format!("| `{n}")) || docs.contains(&format!(", `{n}")),
            "docs/running.md does not document {n} in its metrics table"
        );
    }
}
