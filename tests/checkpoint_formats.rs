//! Checkpoint formats written by older builds keep loading (src/estimators/checkpoint.rs module
//! docs): format 1 is migrated to node statistics exactly as the module docs say, and
//! the format-2 fixture (written by the build that defined format 2) reads back to the
//! statistics of the samples it was made from, sections included; a configuration that adds a
//! linear covariate (the `LINC` section) loads it too.

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

use std::path::Path;
use stu_hil::estimators::checkpoint::{self, Section};
use stu_hil::estimators::grnn::online::node_stats::NodeStats;
use stu_hil::estimators::grnn::online::LiveEstimator;
use stu_hil::estimators::grnn::online::OnlineGrnn;
use stu_hil::estimators::grnn::online::OnlineGrnnConfig;
use stu_hil::estimators::interface::ErrorEstimator;
use stu_hil::estimators::interface::Sample;
use stu_hil::measurement::covariates::Covariates;
use stu_hil::measurement::detector::Detector;

fn fixtures() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

/// Reads the `[A1, A2, B]` accumulators of a format-1 file straight from its bytes (the layout
/// in the module docs of src/estimators/checkpoint.rs), independently of the build's own parser.
fn v1_accumulators(bytes: &[u8]) -> Vec<[f64; 3]> {
    assert_eq!(&bytes[..8], b"STUHILCK");
    assert_eq!(u32::from_le_bytes(bytes[8..12].try_into().unwrap()), 1);
    // header 20, pixels 4, fov 8, step 8, scales 24, axes 3 x 20, sigma 8, learned 8, frozen 1
    let at = 20 + 4 + 8 + 8 + 24 + 60 + 8 + 8 + 1;
    let count = u64::from_le_bytes(bytes[at..at + 8].try_into().unwrap()) as usize;
    let f = |i: usize| f64::from_le_bytes(bytes[i..i + 8].try_into().unwrap());
    (0..count)
        .map(|k| {
            let base = at + 8 + 24 * k;
            [f(base), f(base + 8), f(base + 16)]
        })
        .collect()
}

#[test]
fn a_format_1_checkpoint_is_migrated_to_node_statistics() {
    let path = fixtures().join("checkpoint-v1/model-v1.ckpt");
    let bytes = std::fs::read(&path).unwrap();
    let accumulators = v1_accumulators(&bytes);
    let (model, sections) = checkpoint::decode_with(&path, &bytes).unwrap();
    assert!(sections.is_empty());
    assert_eq!(model.samples_learned(), 9817);
    let stats = model.node_stats();
    assert_eq!(stats.len(), accumulators.len());
    assert_eq!(stats.len(), 289);
    let mut occupied = 0;
    for (n, a) in stats.iter().zip(&accumulators) {
        // The samples at their centre: no position moments; no output spread: Q = A^2 / B.
        assert_eq!((n.s0, n.e), (a[2], [a[0], a[1]]));
        assert_eq!((n.s1, n.s2, n.ex), ([0.0; 2], [0.0; 3], [[0.0; 2]; 2]));
        for k in 0..2 {
            let want = if a[2] > 0.0 { a[k] * a[k] / a[2] } else { 0.0 };
            assert!((n.q[k] - want).abs() <= 1e-15 * want.abs(), "{n:?} {a:?}");
        }
        occupied += usize::from(a[2] > 0.0);
    }
    assert_eq!(occupied, 255);
    // Re-encoded it is a format-2 file that reads back to the same statistics.
    let again = checkpoint::encode(&model);
    assert_eq!(u32::from_le_bytes(again[8..12].try_into().unwrap()), 2);
    assert_eq!(
        checkpoint::decode(&path, &again).unwrap().node_stats(),
        stats
    );
}

/// The fixture's samples: closed-form positions and outputs (no RNG, so any build makes them).
fn fixture_samples() -> Vec<Sample> {
    (0..400)
        .map(|i| {
            let t = i as f64;
            let x = 250.0 * (0.731 * t).sin();
            let y = 250.0 * (0.377 * t + 0.5).cos();
            Sample {
                x_meas_px: x,
                y_meas_px: y,
                covariates: Covariates::default(),
                error_px: [0.05 * (x / 80.0).sin() + 1e-4 * y, -0.03 + 2e-4 * x],
            }
        })
        .collect()
}

fn fixture_config() -> OnlineGrnnConfig {
    OnlineGrnnConfig {
        max_grid_step_px: 64.0,
        ..OnlineGrnnConfig::new(Detector::default())
    }
}

fn fixture_sections() -> Vec<Section> {
    vec![
        Section {
            tag: *b"ESEL",
            bytes: LiveEstimator::LocalLinear.to_bytes(),
        },
        // A tag no build defines: kept, not dropped.
        Section {
            tag: *b"XTRA",
            bytes: b"kept as is".to_vec(),
        },
    ]
}

/// The node statistics ([`NodeStats`]) by brute force: every sample shared bilinearly between the
/// four nodes around it, each piece with its offset from its node.
fn brute_force_stats(samples: &[Sample], side: usize, origin: f64, step: f64) -> Vec<NodeStats> {
    let mut out = vec![NodeStats::default(); side * side];
    for s in samples {
        let gx = (s.x_meas_px - origin) / step;
        let gy = (s.y_meas_px - origin) / step;
        let (ix, iy) = (gx.floor() as usize, gy.floor() as usize);
        for (jx, jy) in [(ix, iy), (ix + 1, iy), (ix, iy + 1), (ix + 1, iy + 1)] {
            let w = (1.0 - (gx - jx as f64).abs()) * (1.0 - (gy - jy as f64).abs());
            let d = [
                s.x_meas_px - (origin + jx as f64 * step),
                s.y_meas_px - (origin + jy as f64 * step),
            ];
            let n = &mut out[jy * side + jx];
            n.s0 += w;
            n.s1 = [n.s1[0] + w * d[0], n.s1[1] + w * d[1]];
            n.s2 = [
                n.s2[0] + w * d[0] * d[0],
                n.s2[1] + w * d[0] * d[1],
                n.s2[2] + w * d[1] * d[1],
            ];
            for a in 0..2 {
                let e = s.error_px[a];
                n.e[a] += w * e;
                n.ex[a] = [n.ex[a][0] + w * e * d[0], n.ex[a][1] + w * e * d[1]];
                n.q[a] += w * e * e;
            }
        }
    }
    out
}

#[test]
fn the_format_2_fixture_reads_back_to_the_statistics_of_its_samples() {
    let path = fixtures().join("checkpoint-v2/model-v2.ckpt");
    let bytes = std::fs::read(&path).unwrap();
    assert_eq!(u32::from_le_bytes(bytes[8..12].try_into().unwrap()), 2);
    let (model, sections) = checkpoint::decode_with(&path, &bytes).unwrap();
    assert_eq!(model.config(), &fixture_config());
    assert_eq!(model.samples_learned(), 400);
    assert_eq!(sections, fixture_sections());
    assert_eq!(
        LiveEstimator::from_bytes(&sections[0].bytes),
        Some(LiveEstimator::LocalLinear)
    );
    let (side, origin, step, bins) = model.lattice_geometry();
    assert_eq!((side, origin, step, bins), (9, -256.0, 64.0, 1));
    let want = brute_force_stats(&fixture_samples(), side, origin, step);
    for (got, want) in model.node_stats().iter().zip(&want) {
        for (g, w) in got.to_array().iter().zip(want.to_array()) {
            assert!(
                (g - w).abs() <= 1e-9 * (1.0 + w.abs()),
                "{got:?} vs {want:?}"
            );
        }
    }
}

/// Writes `tests/fixtures/checkpoint-v2/model-v2.ckpt` (run once by the build that defined
/// format 2; see that directory's README). Ignored: a fixture is never rewritten by CI.
#[test]
#[ignore = "writes the format-2 fixture; run by hand once, never by CI"]
fn write_the_format_2_fixture() {
    let mut model = OnlineGrnn::new(fixture_config(), 40.0).unwrap();
    for s in fixture_samples() {
        model.learn(&s);
    }
    let path = fixtures().join("checkpoint-v2/model-v2.ckpt");
    std::fs::write(path, checkpoint::encode_with(&model, &fixture_sections())).unwrap();
}

/// Samples with a CCD temperature that moves the outputs (for the linear covariate term).
fn thermal_samples() -> Vec<Sample> {
    fixture_samples()
        .into_iter()
        .enumerate()
        .map(|(i, mut s)| {
            let c = -5.0 + 4.0 * (0.1 * i as f64).sin();
            s.covariates.ccd_temp_c = c;
            s.error_px[0] += 0.02 * (c + 5.0);
            s.error_px[1] -= 0.015 * (c + 5.0);
            s
        })
        .collect()
}

fn linear_config() -> OnlineGrnnConfig {
    let mut config = fixture_config();
    config.linear_covariates = [false, true, false];
    config
}

#[test]
fn linear_covariate_moments_survive_a_checkpoint_exactly() {
    let mut model = OnlineGrnn::new(linear_config(), 40.0).unwrap();
    for s in thermal_samples() {
        model.learn(&s);
    }
    model.refresh();
    let path = Path::new("linear.ckpt");
    let bytes = checkpoint::encode_with(&model, &fixture_sections());
    let (back, sections) = checkpoint::decode_with(path, &bytes).unwrap();
    // The model's own section is read into the model, the others come back as written.
    assert_eq!(sections, fixture_sections());
    assert_eq!(back.config(), &linear_config());
    let (m0, r0) = model.linear_state().unwrap();
    let (m1, r1) = back.linear_state().unwrap();
    assert_eq!((m0, r0), (m1, r1));
    assert_eq!(back.linear_term(), model.linear_term());
    let p = Covariates {
        ccd_temp_c: -2.0,
        ..Covariates::default()
    };
    assert_eq!(
        back.estimate(30.0, -40.0, &p),
        model.estimate(30.0, -40.0, &p)
    );
    // Written again from what was read: the same bytes.
    assert_eq!(checkpoint::encode_with(&back, &sections), bytes);
}

#[test]
fn a_format_2_checkpoint_loads_under_a_configuration_that_adds_a_linear_covariate() {
    let dir = std::env::temp_dir().join(format!("stu-hil-linear-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("model.ckpt");
    std::fs::copy(fixtures().join("checkpoint-v2/model-v2.ckpt"), &path).unwrap();
    let loaded = checkpoint::load(&path, &linear_config()).unwrap().unwrap();
    let mut model = loaded.model;
    assert_eq!(model.config(), &linear_config());
    // What the file learned is kept as it was: the statistics of its samples.
    let (side, origin, step, _) = model.lattice_geometry();
    let want = brute_force_stats(&fixture_samples(), side, origin, step);
    for (got, want) in model.node_stats().iter().zip(&want) {
        for (g, w) in got.to_array().iter().zip(want.to_array()) {
            assert!((g - w).abs() <= 1e-9 * (1.0 + w.abs()));
        }
    }
    // Its samples carry no temperature: no term until samples with one are learned.
    assert!(model.linear_term().is_none());
    for s in thermal_samples() {
        model.learn(&s);
    }
    model.refresh();
    let term = model.linear_term().expect("a term from the new samples");
    let slope = term.slope_at(0.0, 0.0, 1);
    assert!(
        (slope[0] - 0.02).abs() < 0.004 && (slope[1] + 0.015).abs() < 0.004,
        "{slope:?}"
    );
    // Saved with the term, it does not load under a configuration that drops it.
    checkpoint::save(&path, &model).unwrap();
    let dropped = checkpoint::load(&path, &fixture_config());
    assert!(
        matches!(
            dropped,
            Err(checkpoint::CheckpointError::Incompatible { .. })
        ),
        "{dropped:?}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
