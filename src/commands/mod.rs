//! One module per `v2x` subcommand.

pub mod bench;
pub mod bench_archs;
pub mod bench_detector;
pub mod bench_profile;
pub mod bev_picture;
pub mod docs;
pub mod eval;
pub mod fuzz;
pub mod heatmaps;
pub mod plot;
pub mod run;
pub mod sim;
pub mod sweep;
pub mod sweep_pooled;
pub mod tables;
pub mod tables_fig7;
pub mod tables_intervals;
pub mod tables_settings;
pub mod tables_training;
pub mod train;
