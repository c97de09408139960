//! One module per `v2x` subcommand.

pub mod run;
pub mod sim;
