//! Measurements of docs/estimators.md, "Chosen by the data, offline": every
//! `calibrate` candidate (GRNN at its leave-one-out sigma, local-linear at its own, the exact
//! GP) and `auto` on n = 4 500 samples with 0.02 px noise, scored on the 101 x 101 grid inset
//! 6 px and edge to edge (`stu_hil::studies::scoring`). Also writes, per shape, the samples, the
//! query points of both grids and the truth there, for `scripts/sklearn_gp_compare.py`, and the
//! edge-to-edge residual maps of what `auto` picks (`OUT_DIR/figures/*.svg`).
//!
//! `cargo run --release --example gp_compare -- OUT_DIR [--files-only | --maps-of gp|gp-trend]
//! [SHAPE@SEED ...]` (`--maps-of`: fit that one GP candidate alone, score it and draw its maps)
//! (default: the six shapes and sample seeds of `tests/calibrate_cli.rs`).

use std::io::Write;
use stu_hil::estimators::gp::{GaussianProcess, GpOptions};
use stu_hil::estimators::grnn::exact::ExactGrnn;
use stu_hil::estimators::interface::ErrorEstimator;
use stu_hil::estimators::interface::InputScale;
use stu_hil::estimators::interface::Sample;
use stu_hil::estimators::select::fit_candidates;
use stu_hil::measurement::covariates::Covariates;
use stu_hil::measurement::detector::Detector;
use stu_hil::measurement::distortion::DistortionField;
use stu_hil::measurement::distortion::Shape;
use stu_hil::measurement::distortion::ShapeField;
use stu_hil::studies::reproduce::generate_samples;
use stu_hil::studies::scoring::{residual_field, summarize, ScoreGrid};
use stu_hil::support::figures::Map;

/// The shapes and sample seeds of `tests/calibrate_cli.rs` (the last two are the random shapes
/// whose seeds were fixed before any tuning).
const SHAPES: [&str; 6] = [
    "paper@11",
    "radial@12",
    "legendre:1@13",
    "legendre:2@14",
    "legendre:4242@15",
    "legendre:5077@16",
];

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let out = std::path::PathBuf::from(
        args.next()
            .ok_or("usage: gp_compare OUT_DIR [--files-only] [SHAPE@SEED ...]")?,
    );
    let mut files_only = false;
    let mut maps_of = None;
    let mut shapes = Vec::new();
    while let Some(a) = args.next() {
        if a == "--files-only" {
            files_only = true;
        } else if a == "--maps-of" {
            maps_of = Some(args.next().ok_or("--maps-of gp|gp-trend")?);
        } else {
            shapes.push(a);
        }
    }
    if shapes.is_empty() {
        shapes = SHAPES.map(String::from).to_vec();
    }
    std::fs::create_dir_all(&out)?;
    let detector = Detector::default();
    let p = Covariates::default();
    println!("shape,estimator,loo_rms_px,inset6_worst_px,inset6_rms_px,edge_worst_px,edge_rms_px,chosen,fit_s");
    for spec in &shapes {
        let (name, seed) = spec.split_once('@').unwrap_or((spec.as_str(), "1"));
        let seed: u64 = seed.parse()?;
        let shape = Shape::parse(name).ok_or("unknown shape")?;
        let field = ShapeField::new(shape, &detector, 0.1);
        let tag = name.replace(':', "-");
        let samples = write_inputs(&out, &tag, &field, &detector, seed)?;
        if files_only {
            continue;
        }
        if let Some(kind) = &maps_of {
            // One GP candidate alone (what the table says `auto` picks): its scores and maps.
            let options = match kind.as_str() {
                "gp" => GpOptions::default(),
                "gp-trend" => GpOptions::default().with_trend(),
                _ => return Err("--maps-of gp|gp-trend".into()),
            };
            let gp = GaussianProcess::fit(&samples, InputScale::POSITION_ONLY, &options)?;
            let inset = summarize(&residual_field(
                &field,
                Some(&gp),
                &detector,
                &ScoreGrid::INSET_6,
                &p,
            ));
            let edge = summarize(&residual_field(
                &field,
                Some(&gp),
                &detector,
                &ScoreGrid::EDGE_TO_EDGE,
                &p,
            ));
            println!(
                "{name},{kind},{:.6},{:.5},{:.5},{:.5},{:.5},,",
                gp.loo_rms_px(),
                inset.worst_px,
                inset.rms_px,
                edge.worst_px,
                edge.rms_px
            );
            write_maps(&out, &tag, name, seed, kind, &gp, &field, &detector)?;
            continue;
        }
        let start = std::time::Instant::now();
        let model = ExactGrnn::from_samples(&samples, InputScale::POSITION_ONLY, 1.0);
        let all = fit_candidates(&model, &samples, 4.0, 200.0, &GpOptions::default())?
            .ok_or("too few samples")?;
        let fit_s = start.elapsed().as_secs_f64();
        let chosen = all.selection.chosen;
        let mut rows: Vec<(String, f64, &dyn ErrorEstimator)> = all
            .selection
            .candidates
            .iter()
            .zip(&all.fitted)
            .map(|(c, e)| {
                (
                    c.name.to_string(),
                    c.loo_rms_px,
                    e.as_ref() as &dyn ErrorEstimator,
                )
            })
            .collect();
        rows.push((
            format!("auto({})", all.selection.candidates[chosen].name),
            all.selection.candidates[chosen].loo_rms_px,
            all.fitted[chosen].as_ref(),
        ));
        let last = rows.len() - 1;
        for (k, (label, loo, est)) in rows.iter().enumerate() {
            let inset = summarize(&residual_field(
                &field,
                Some(*est),
                &detector,
                &ScoreGrid::INSET_6,
                &p,
            ));
            let edge = summarize(&residual_field(
                &field,
                Some(*est),
                &detector,
                &ScoreGrid::EDGE_TO_EDGE,
                &p,
            ));
            println!(
                "{name},{label},{loo:.6},{:.5},{:.5},{:.5},{:.5},{},{fit_s:.1}",
                inset.worst_px,
                inset.rms_px,
                edge.worst_px,
                edge.rms_px,
                u8::from(k == chosen || k == last)
            );
        }
        write_maps(
            &out,
            &tag,
            name,
            seed,
            all.selection.candidates[chosen].name,
            all.fitted[chosen].as_ref(),
            &field,
            &detector,
        )?;
        for c in &all.selection.candidates[2..] {
            eprintln!("{name} {}: {}", c.name, c.parameters);
        }
    }
    Ok(())
}

/// The shape's 4 500 samples (seed `seed`) rounded as `stu-hil simulate-samples` writes them,
/// written to `OUT/TAG.samples.csv` with the query points of both scoring grids and the truth
/// there (`OUT/TAG.{inset6,edge}.query.csv`).
fn write_inputs(
    out: &std::path::Path,
    tag: &str,
    field: &ShapeField,
    detector: &Detector,
    seed: u64,
) -> Result<Vec<Sample>, Box<dyn std::error::Error>> {
    let p = Covariates::default();
    // As `stu-hil simulate-samples` writes them (6 decimals), so that these are the samples
    // `calibrate` reads in the test.
    let round = |v: f64| (v * 1e6).round() / 1e6;
    let samples: Vec<Sample> = generate_samples(field, detector, 4500, 0.02, seed)
        .iter()
        .map(|s| {
            let (xm, ym) = (round(s.x_meas_px), round(s.y_meas_px));
            let (xr, yr) = (
                round(s.x_meas_px - s.error_px[0]),
                round(s.y_meas_px - s.error_px[1]),
            );
            Sample::from_positions((xm, ym), (xr, yr), s.covariates)
        })
        .collect();
    let mut f = std::fs::File::create(out.join(format!("{tag}.samples.csv")))?;
    writeln!(f, "x_meas_px,y_meas_px,dx_px,dy_px")?;
    for s in &samples {
        writeln!(
            f,
            "{:.9},{:.9},{:.9},{:.9}",
            s.x_meas_px, s.y_meas_px, s.error_px[0], s.error_px[1]
        )?;
    }
    for (grid, label) in [
        (ScoreGrid::INSET_6, "inset6"),
        (ScoreGrid::EDGE_TO_EDGE, "edge"),
    ] {
        let mut f = std::fs::File::create(out.join(format!("{tag}.{label}.query.csv")))?;
        writeln!(f, "x_meas_px,y_meas_px,truth_dx_px,truth_dy_px")?;
        let axis = grid.axis(detector);
        for &y in &axis {
            for &x in &axis {
                let t = field.offset_px(x, y, &p);
                writeln!(f, "{:.9},{:.9},{:.9},{:.9}", x + t[0], y + t[1], t[0], t[1])?;
            }
        }
    }
    Ok(samples)
}

/// The full-detector (edge-to-edge) residual maps of `estimator`, one per axis, colour limit the
/// 0.02 px bar, as `OUT_DIR/figures/TAG-residual-{x,y}.svg`.
#[allow(clippy::too_many_arguments)]
fn write_maps(
    out: &std::path::Path,
    tag: &str,
    name: &str,
    seed: u64,
    estimator_name: &str,
    estimator: &dyn ErrorEstimator,
    field: &ShapeField,
    detector: &Detector,
) -> Result<(), Box<dyn std::error::Error>> {
    let edge = residual_field(
        field,
        Some(estimator),
        detector,
        &ScoreGrid::EDGE_TO_EDGE,
        &Covariates::default(),
    );
    let figures = out.join("figures");
    std::fs::create_dir_all(&figures)?;
    for (axis, label) in ["x", "y"].iter().enumerate() {
        let map = Map {
            title: format!(
                "{name}: residual {label} of {estimator_name} (what auto picks), edge to edge; n = 4 500, 0.02 px noise, samples seed {seed}"
            ),
            values: edge.iter().map(|r| r[axis]).collect(),
            side: ScoreGrid::EDGE_TO_EDGE.points,
            half_extent_px: detector.half_extent_px(),
            limit: 0.02,
            unit: "px".into(),
        };
        std::fs::write(
            figures.join(format!("{tag}-residual-{label}.svg")),
            map.to_svg()?,
        )?;
    }
    Ok(())
}
