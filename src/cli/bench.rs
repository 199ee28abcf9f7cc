//! `stu-hil bench`: its options.

/// Options of `stu-hil bench`.
#[derive(Debug, Clone, clap::Args)]
pub struct BenchArgs {
    /// Exposures for the latency run.
    #[arg(long, default_value_t = 1_000)]
    pub latency_exposures: u32,
    /// Exposure rate of the latency run, Hz.
    #[arg(long, default_value_t = 100.0)]
    pub rate: f64,
    /// Exposures in the replayed file of the throughput run.
    #[arg(long, default_value_t = 50_000)]
    pub replay_exposures: u32,
}
