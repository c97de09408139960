//! `v2x-fusion`: the fusion server process. Spawned by `v2x run`.

use clap::Parser;
use v2x::processes::shell::{ProcessArgs, main_with};

#[derive(Parser)]
#[command(
    name = "v2x-fusion",
    about = "The fusion server process of a v2x run (spawned by `v2x run`)"
)]
struct Cli {
    #[command(flatten)]
    common: ProcessArgs,
    /// Directory of ground truth per world and frame, shared by the runs of
    /// a sweep (computed once per world instead of once per run).
    #[arg(long, value_name = "DIR")]
    truth_cache: Option<std::path::PathBuf>,
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    main_with(&cli.common, |scenario, keys, commands, output| {
        v2x::processes::fusion::run(
            scenario,
            &cli.common,
            cli.truth_cache.as_deref(),
            keys,
            commands,
            output,
        )
        .map_err(|e| e.to_string())
    })
}
