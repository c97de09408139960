//! `v2x-channel`: the channel emulator process. Spawned by `v2x run`.

use clap::Parser;
use fusion_server::report::TimeMode;
use v2x::processes::shell::{ProcessArgs, main_with};

#[derive(Parser)]
#[command(
    name = "v2x-channel",
    about = "The channel emulator process of a v2x run (spawned by `v2x run`)"
)]
struct Cli {
    #[command(flatten)]
    common: ProcessArgs,
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    main_with(&cli.common, |scenario, keys, commands, output| {
        let realtime = cli.common.time == TimeMode::Realtime;
        v2x::processes::channel::run(scenario, &cli.common, keys, realtime, commands, output).map_err(|e| e.to_string())
    })
}
