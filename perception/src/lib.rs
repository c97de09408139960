//! Perception models on candle: PointPillar and camera encoders, detection
//! head, losses, rotated NMS, AP evaluation, datasets and training.
//! RG-Attn and the cooperative architectures build on these (fusion issue).

pub mod allocator;
pub mod anchors;
pub mod ap;
pub mod architectures;
pub mod augment;
pub mod autoencoder;
pub mod bootstrap;
pub mod boxes;
pub mod camera;
pub mod config;
pub mod coop;
pub mod coop_input;
pub mod coop_train;
pub mod dataset;
pub mod delayed;
pub mod detector;
pub mod error;
pub mod eval;
pub mod fast_bn;
pub mod fast_conv;
pub mod head;
pub mod heatmap;
pub mod init;
pub mod layers;
pub mod losses;
pub mod nms;
pub mod occupancy;
pub mod optim;
pub mod parallel;
pub mod pillars;
pub mod plateau;
pub mod pointpillar;
pub mod pyramid;
pub mod recipe;
pub mod rg_attn;
pub mod sample;
pub mod sampler;
pub mod selection;
pub mod train;
pub mod train_log;
pub mod visibility;
pub mod warp;
pub mod weights;
pub mod zoo;

#[cfg(test)]
mod test_support;
