//! `v2x-channel`: the channel emulator process. Spawned by `v2x run`.

use clap::Parser;
use v2x::processes::shell::{ProcessArgs, main_with};

#[derive(Parser)]
#[command(
    name = "v2x-channel",
    about = "The channel emulator process of a v2x run (spawned by `v2x run`)"
)]
struct Cli {
    #[command(flatten)]
    common: ProcessArgs,
    /// virtual (ticked by the orchestrator) or realtime (on the wall clock).
    #[arg(long, default_value = "virtual")]
    time: String,
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    main_with(&cli.common, |scenario, input, output| {
        let realtime = match cli.time.as_str() {
            "virtual" => false,
            "realtime" => true,
            other => return Err(format!("--time {other}: expected virtual or realtime")),
        };
        v2x::processes::channel::run(scenario, &cli.common, realtime, input, output).map_err(|e| e.to_string())
    })
}
