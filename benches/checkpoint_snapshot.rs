//! What a checkpoint costs the event loop: taking a [`Snapshot`] (the node statistics copied)
//! against cloning the whole model, and the encoding and crash-safe write that run off the loop,
//! for the model of `examples/uart-tracker.toml` (8 px grid, 11 CCD-temperature nodes: a
//! checkpoint of about 5.2 MB).
//!
//! ```text
//! cargo bench --bench checkpoint_snapshot
//! ```

// Measurement code, not the product: unwrap and expect allowed.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)]

use std::time::{Duration, Instant};
use stu_hil::estimators::checkpoint::{self, Snapshot};
use stu_hil::estimators::grnn::online::OnlineGrnn;
use stu_hil::estimators::interface::Sample;
use stu_hil::measurement::covariates::Covariates;

/// The median of `runs` timings of `f`.
fn median(runs: usize, mut f: impl FnMut()) -> Duration {
    let mut t: Vec<Duration> = (0..runs)
        .map(|_| {
            let start = Instant::now();
            f();
            start.elapsed()
        })
        .collect();
    t.sort_unstable();
    t[runs / 2]
}

fn main() {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/examples/uart-tracker.toml"
    ))
    .expect("examples/uart-tracker.toml");
    let path = std::path::Path::new("uart-tracker.toml");
    let settings = stu_hil::config::ConfigFile::parse(path, &text)
        .and_then(|f| f.validate())
        .expect("a valid example");
    let mut model = OnlineGrnn::new(settings.model, 20.0).expect("a model");
    for i in 0..50_000u32 {
        model.learn(&Sample {
            x_meas_px: f64::from(i % 480) - 240.0,
            y_meas_px: f64::from((i * 7) % 480) - 240.0,
            covariates: Covariates {
                ccd_temp_c: f64::from(i % 21) - 10.0,
                ..Covariates::default()
            },
            error_px: [0.01, -0.02],
        });
    }
    model.refresh();
    let dir = std::env::temp_dir().join(format!("stu-bench-snapshot-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("a scratch directory");
    let file = dir.join("m.ckpt");
    let snapshot = Snapshot::of(&model, Vec::new());
    let bytes = snapshot.encode().len();
    let clone = median(31, || drop(std::hint::black_box(model.clone())));
    let snap = median(31, || {
        drop(std::hint::black_box(Snapshot::of(&model, Vec::new())))
    });
    let encode = median(31, || drop(std::hint::black_box(snapshot.encode())));
    let save = median(11, || {
        checkpoint::save_snapshot(&file, &snapshot).expect("a checkpoint written")
    });
    println!("checkpoint {:.1} MB", bytes as f64 / 1e6);
    println!("on the loop: model clone {clone:?}, snapshot {snap:?}");
    println!("off the loop: encode {encode:?}, encode + crash-safe write {save:?}");
    let _ = std::fs::remove_dir_all(&dir);
}
