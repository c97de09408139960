//! Perception models on candle: PointPillar and camera encoders, detection
//! head, losses, rotated NMS, AP evaluation, datasets and training.
//! RG-Attn and the cooperative architectures build on these (fusion issue).

pub mod anchors;
pub mod ap;
pub mod boxes;
pub mod config;
pub mod losses;
pub mod nms;
pub mod pillars;
