//! How a test says it did not run: one `SKIP <test>: <why>` line on stdout, also appended to
//! the file the environment variable `STU_HIL_SKIPPED` names (`.ci/run` sets it and prints
//! that file as its last step), so that no skip is silent.
//!
//! Two kinds: [`impossible`], a feature this machine cannot have at all (SocketCAN on a kernel
//! without AF_CAN), which skips everywhere; and [`missing`], a dependency that can be installed,
//! which skips on a developer's machine and fails under `CI=true` (`.ci/run` installs it).

#![allow(dead_code)] // each test binary uses the kind of skip it needs

use std::io::Write;

fn record(test: &str, why: &str) {
    let line = format!("SKIP {test}: {why}");
    println!("{line}");
    // stderr as well: the harness captures stdout of a passing test unless asked not to.
    eprintln!("{line}");
    if let Some(path) = std::env::var_os("STU_HIL_SKIPPED") {
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path);
        match file {
            Ok(mut f) => {
                let _ = writeln!(f, "{line}");
            }
            Err(e) => panic!("cannot append the skip to {path:?}: {e}"),
        }
    }
}

/// Skip: this machine cannot have the feature (the reason names what is absent).
pub fn impossible(test: &str, why: &str) {
    record(test, why);
}

/// Skip outside CI; under `CI=true` a missing dependency is a failure.
pub fn missing(test: &str, why: &str) {
    assert_ne!(
        std::env::var("CI").as_deref(),
        Ok("true"),
        "{test}: CI=true and a dependency is missing: {why}"
    );
    record(test, why);
}
