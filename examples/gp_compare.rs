//! Measurements of the README section "Beyond the GRNN: a Gaussian process": every
//! `calibrate` candidate (GRNN at its leave-one-out sigma, local-linear at its own, the exact
//! GP) and `auto` on n = 4 500 samples with 0.02 px noise, scored on the 101 x 101 grid inset
//! 6 px and edge to edge (`stu_hil::scoring`). Also writes, per shape, the samples, the query
//! points of the inset grid and the truth there, for `scripts/sklearn_gp_compare.py`.
//!
//! `cargo run --release --example gp_compare -- OUT_DIR [SHAPE ...]`

use std::io::Write;
use stu_hil::detector::Detector;
use stu_hil::distortion::{Covariates, DistortionField, Shape, ShapeField};
use stu_hil::estimator_select::fit_candidates;
use stu_hil::grnn::exact::ExactGrnn;
use stu_hil::grnn::gp::GpOptions;
use stu_hil::grnn::{ErrorEstimator, InputScale};
use stu_hil::reproduce::generate_samples;
use stu_hil::scoring::{residual_field, summarize, ScoreGrid};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let out = std::path::PathBuf::from(args.next().ok_or("usage: gp_compare OUT_DIR [SHAPE ...]")?);
    let mut shapes: Vec<String> = args.collect();
    if shapes.is_empty() {
        shapes = [
            "paper",
            "radial",
            "legendre:1",
            "legendre:2",
            "legendre:301",
            "legendre:302",
        ]
        .map(String::from)
        .to_vec();
    }
    std::fs::create_dir_all(&out)?;
    let detector = Detector::default();
    let p = Covariates::default();
    println!("shape,estimator,loo_rms_px,inset6_worst_px,inset6_rms_px,edge_worst_px,edge_rms_px,chosen,fit_s");
    for name in &shapes {
        let shape = Shape::parse(name).ok_or("unknown shape")?;
        let field = ShapeField::new(shape, &detector, 0.1);
        let samples = generate_samples(&field, &detector, 4500, 0.02, 1);
        let tag = name.replace(':', "-");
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
            let axis = grid.axis(&detector);
            for &y in &axis {
                for &x in &axis {
                    let t = field.offset_px(x, y, &p);
                    writeln!(f, "{:.9},{:.9},{:.9},{:.9}", x + t[0], y + t[1], t[0], t[1])?;
                }
            }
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
                u8::from(k == chosen || k == 3)
            );
        }
        eprintln!("{name}: {}", all.selection.candidates[2].parameters);
    }
    Ok(())
}
