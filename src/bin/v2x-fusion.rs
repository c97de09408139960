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
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    main_with(&cli.common, |scenario, keys, commands, output| {
        v2x::processes::fusion::run(scenario, &cli.common, keys, commands, output).map_err(|e| e.to_string())
    })
}
