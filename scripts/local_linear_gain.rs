//! The local-linear figures of docs/reproduce.md ("lowers the RMS by N% and the mean worst case
//! by M% at 0.02 px noise"), computed at full precision from the same reproduction as its table
//! (`stu-hil reproduce`: the paper's section 5 example, 5 seeds, pinned 0.1 px pattern).
//!
//! Run: `cargo run --release --example local-linear-gain` (about 20 s; `-- NOISE_PX` for
//! another noise level). Prints, per method, the mean worst case and RMS over the seeds, then
//! the local-linear variant's change against the GRNN with its leave-one-out sigma.

use stu_hil::studies::reproduce::{self, names, ReproduceConfig};

fn main() -> Result<(), String> {
    let noise: f64 = match std::env::args().nth(1) {
        Some(a) => a.parse().map_err(|e| format!("noise {a:?}: {e}"))?,
        None => 0.02,
    };
    let config = ReproduceConfig {
        noise_levels_px: vec![noise],
        ..ReproduceConfig::default()
    };
    let tables = reproduce::run(&config).map_err(|e| e.to_string())?;
    let table = tables.first().ok_or("no table")?;
    let means = |name: &str| -> Result<(f64, f64), String> {
        let m = table.method(name).ok_or(format!("no method {name}"))?;
        if m.scores.len() != config.seeds.len() {
            return Err(format!(
                "{name}: {} scores for {} seeds",
                m.scores.len(),
                config.seeds.len()
            ));
        }
        let n = m.scores.len() as f64;
        Ok((
            m.scores.iter().map(|s| s.worst_px).sum::<f64>() / n,
            m.scores.iter().map(|s| s.rms_px).sum::<f64>() / n,
        ))
    };
    let (grnn, local) = (means(names::GRNN_CV)?, means(names::LOCAL_LINEAR)?);
    println!("noise {noise} px, {} seeds", config.seeds.len());
    println!(
        "  {:<28} mean worst {:.5} px, mean RMS {:.5} px",
        names::GRNN_CV,
        grnn.0,
        grnn.1
    );
    println!(
        "  {:<28} mean worst {:.5} px, mean RMS {:.5} px",
        names::LOCAL_LINEAR,
        local.0,
        local.1
    );
    println!(
        "local-linear vs GRNN (leave-one-out sigma): RMS {:+.1}%, mean worst case {:+.1}%",
        100.0 * (local.1 / grnn.1 - 1.0),
        100.0 * (local.0 / grnn.0 - 1.0)
    );
    Ok(())
}
