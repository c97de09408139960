//! One module per `v2x` subcommand.

pub mod sim;
