//! `stu-hil model`: inspect, export or merge learned models (checkpoint files).

use crate::cli::outputs::check_outputs_are_not_inputs;
use crate::estimators::checkpoint;
use clap::Subcommand;
use std::path::{Path, PathBuf};

#[derive(Subcommand)]
pub enum ModelCommand {
    /// Print a model's layout and learning state.
    Inspect {
        /// Checkpoint file.
        checkpoint: PathBuf,
        /// Also draw the learned map beside its coverage (n_eff) and standard errors into this
        /// directory (model_maps.svg and .png).
        #[arg(long)]
        figures: Option<PathBuf>,
    },
    /// Export a model's map as a distortion grid CSV (x_px,y_px,dx_px,dy_px).
    ExportGrid {
        checkpoint: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Largest grid spacing, px.
        #[arg(long, default_value_t = 8.0)]
        grid_step: f64,
    },
    /// Merge N models of the same layout (accumulators add exactly) into a new checkpoint:
    /// `model merge OUT IN...` (OUT must not exist yet) or `model merge --out OUT IN...`.
    Merge {
        /// OUT then the inputs, or only the inputs with --out.
        #[arg(required = true, num_args = 1..)]
        paths: Vec<PathBuf>,
        #[arg(long)]
        out: Option<PathBuf>,
        /// Sigma of the merged model, px, or `rate`: the sigma of the input with the most
        /// samples scaled by (n_total / n_input)^(-1/(d+4)).
        #[arg(long, default_value = "rate")]
        sigma: String,
    },
}

/// `stu-hil model`: run the subcommand.
pub fn run_model(command: ModelCommand) -> Result<(), String> {
    match command {
        ModelCommand::Inspect {
            checkpoint: path,
            figures,
        } => inspect(&path, figures),
        ModelCommand::ExportGrid {
            checkpoint: path,
            out,
            grid_step,
        } => export_grid(&path, &out, grid_step),
        ModelCommand::Merge { paths, out, sigma } => merge(paths, out, &sigma),
    }
}

/// Read a checkpoint: the model and the format version of its header.
fn read_versioned(
    path: &Path,
) -> Result<(crate::estimators::grnn::online::OnlineGrnn, Option<u32>), String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: cannot read: {e}", path.display()))?;
    let model = checkpoint::decode(path, &bytes).map_err(|e| e.to_string())?;
    Ok((model, checkpoint::header_version(&bytes)))
}

/// `model inspect`: print the layout and learning state, and draw the maps into `figures`.
fn inspect(path: &Path, figures: Option<PathBuf>) -> Result<(), String> {
    let (m, version) = read_versioned(path)?;
    let c = m.config();
    let occupied = m.accumulators().iter().filter(|a| a[2] > 0.0).count();
    let total_weight: f64 = m.accumulators().iter().map(|a| a[2]).sum();
    println!("checkpoint       {}", path.display());
    if let Some(v) = version {
        println!("format           {v}");
    }
    println!(
        "detector         {} px, {} deg",
        c.detector.pixels, c.detector.fov_deg
    );
    println!(
        "grid             step {:.2} px, {} centres, {} with data",
        m.grid_step_px(),
        m.accumulators().len(),
        occupied
    );
    println!(
        "covariate scales b_v {} px/mag, ccd {} px/C, optics {} px/C",
        c.scale.b_v_px_per_mag, c.scale.ccd_px_per_c, c.scale.optics_px_per_c
    );
    if let Some(term) = m.linear_term() {
        println!("{}", term.describe());
    }
    println!("sigma            {:.2} px", m.sigma_px());
    println!(
        "samples learned  {} (accumulated weight {:.1}, priors included)",
        m.samples_learned(),
        total_weight
    );
    println!(
        "learning         {}",
        if m.is_frozen() { "frozen" } else { "active" }
    );
    println!("memory           {} bytes", m.memory_bytes());
    if let Some(dir) = figures {
        let p = m.reference_covariates(crate::measurement::covariates::Covariates::default());
        // A format-1 checkpoint kept no squared outputs (its migrated ones carry no
        // spread), so its map shows the coverage without standard errors.
        let squares: Option<Vec<[f64; 2]>> =
            (version >= Some(2)).then(|| m.node_stats().iter().map(|n| n.q).collect());
        let drawn = crate::estimators::uncertainty::draw_bounded_maps(
            &dir,
            "model_maps",
            &m,
            &p,
            squares.as_deref(),
        )
        .map_err(|e| e.to_string())?;
        println!(
            "maps             {} in {}",
            drawn.join(" | "),
            dir.display()
        );
    }
    Ok(())
}

/// `model export-grid`: the map as a distortion grid CSV, with uncertainty columns where the
/// checkpoint keeps the spread.
fn export_grid(path: &Path, out: &Path, grid_step: f64) -> Result<(), String> {
    use crate::estimators::interface::ErrorEstimator;
    let (m, version) = read_versioned(path)?;
    if !(grid_step.is_finite() && grid_step >= 0.5) {
        return Err(format!("--grid-step {grid_step} px must be at least 0.5"));
    }
    // A linear covariate at its reference value: the grid is the position map.
    let p = m.reference_covariates(crate::measurement::covariates::Covariates::default());
    let grid = crate::measurement::distortion::DistortionGrid::sample(
        &m.config().detector,
        grid_step,
        |x, y| m.estimate(x, y, &p).unwrap_or([0.0, 0.0]),
    );
    // n_eff and standard errors from the accumulators (format 2 keeps the squared
    // outputs they need; a format-1 checkpoint has none, so its grid goes without).
    let with = crate::estimators::uncertainty::attach_bounded(&grid, &m, &p, version >= Some(2));
    let columns = if with.is_some() {
        " with n_eff,se_x_px,se_y_px"
    } else {
        " (a format-1 checkpoint keeps no output spread: no uncertainty columns)"
    };
    let grid = with.unwrap_or(grid);
    crate::support::atomic_file::write_atomic(out, grid.to_csv().as_bytes())
        .map_err(|e| format!("{}: cannot write: {e}", out.display()))?;
    eprintln!(
        "model: wrote {} nodes to {}{columns}",
        grid.nodes().count(),
        out.display()
    );
    Ok(())
}

/// `model merge`: add the inputs' accumulators into a new checkpoint.
fn merge(paths: Vec<PathBuf>, out: Option<PathBuf>, sigma: &str) -> Result<(), String> {
    use crate::offline::calibrate_scale::{merge_models, MergeSigma};
    let (out, inputs) = match out {
        Some(out) => (out, paths),
        None => {
            let mut paths = paths.into_iter();
            let out = paths.next().ok_or("model merge: give OUT and the inputs")?;
            if out.exists() {
                return Err(format!(
                    "model merge: {} exists; the first path is the output (OUT IN...): use --out to overwrite",
                    out.display()
                ));
            }
            (out, paths.collect())
        }
    };
    if inputs.is_empty() {
        return Err("model merge: no input models".into());
    }
    let sigma = if sigma == "rate" {
        MergeSigma::Rate
    } else {
        let value: f64 = sigma
            .trim()
            .parse()
            .map_err(|_| format!("--sigma `{sigma}` is neither a number of pixels nor `rate`"))?;
        MergeSigma::Fixed(
            crate::config::model::check_sigma_px(value).map_err(|m| format!("--sigma: {m}"))?,
        )
    };
    let input_refs: Vec<(&str, &std::path::Path)> =
        inputs.iter().map(|p| ("input", p.as_path())).collect();
    check_outputs_are_not_inputs(&input_refs, &[("--out", Some(out.as_path()))])?;
    let merged = merge_models(&inputs, sigma).map_err(|e| e.to_string())?;
    crate::support::atomic_file::write_atomic(&out, &checkpoint::encode(&merged))
        .map_err(|e| format!("{}: cannot write: {e}", out.display()))?;
    eprintln!(
        "model: merged {} models, {} samples, sigma {:.2} px, into {}",
        inputs.len(),
        merged.samples_learned(),
        merged.sigma_px(),
        out.display()
    );
    Ok(())
}
