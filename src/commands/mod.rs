//! One module per `v2x` subcommand.

pub mod bench;
pub mod run;
pub mod sim;
