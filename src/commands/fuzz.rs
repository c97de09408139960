//! `v2x fuzz`: structured hostile messages through the receiving path of a
//! run (`crate::fuzz`); prints what the cases came to and fails on a panic.

use anyhow::{Result, bail};
use std::path::PathBuf;

/// Arguments of `v2x fuzz`.
#[derive(Debug, Clone, clap::Args)]
pub struct FuzzArgs {
    /// Hostile cases to run.
    #[arg(long, default_value_t = 10_000)]
    pub cases: u64,
    /// Seed of the case generator (a failing case is reproduced by its seed and number).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Run the detector on every N-th decoded message (0: never).
    #[arg(long, default_value_t = 1000)]
    pub detect_every: u64,
    /// The scenario whose variants (ptp, early, late, single_lidar) receive the cases.
    #[arg(long, default_value = "scenarios/dair_like.toml")]
    pub scenario: PathBuf,
    /// Also write the report as JSON here.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Runs the cases; an error if any panicked or the emulator sent something invalid.
pub fn fuzz(args: &FuzzArgs) -> Result<crate::fuzz::FuzzReport> {
    let report = crate::fuzz::run(&args.scenario, args.cases, args.seed, args.detect_every)?;
    let text = serde_json::to_string_pretty(&report)?;
    println!("{text}");
    if let Some(p) = &args.out {
        std::fs::write(p, &text).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
    }
    if report.panics > 0 {
        bail!(
            "{} of {} cases panicked: {:?}",
            report.panics,
            report.cases,
            report.panic_examples
        );
    }
    if report.invalid_emulator_outputs > 0 {
        bail!("the emulator sent {} invalid messages", report.invalid_emulator_outputs);
    }
    Ok(report)
}
