//! The synthetic world that v2x agents sense: a deterministic function of the
//! scenario's seed and the frame index.
//!
//! - [`scenario`]: the TOML schema, `--set` overrides and validation.
//! - [`roads`], [`objects`], [`traffic`], [`world`]: layouts, buildings, moving
//!   and parked vehicles, distractors, agent motion.
//! - [`raycast`], [`materials`], [`lidar`], [`camera`]: the sensors.
//! - [`ground_truth`], [`frame_truth`]: boxes in any frame, visibility and the
//!   evaluation rule.
//! - [`capture`]: what one agent senses at frame f, from (scenario, agent, f)
//!   alone, as an agent process needs it.
//! - [`cache_dir`]: entries derived from one world's simulation, kept
//!   between the runs of a sweep.
//! - [`viz`]: PNG output and the bird's-eye view.

pub mod cache_dir;
pub mod camera;
pub mod capture;
pub mod export;
pub mod files;
pub mod frame_truth;
pub mod frames;
pub mod ground_truth;
pub mod lidar;
pub mod materials;
pub mod objects;
pub mod raycast;
pub mod rng;
pub mod roads;
pub mod scenario;
pub mod traffic;
pub mod viz;
pub mod world;

pub use capture::{AgentCapture, Simulator};
pub use scenario::{Scenario, ScenarioError};
pub use world::{World, WorldFrame};
