//! Perception models on candle: PointPillar and camera encoders, RG-Attn, pyramid
//! fusion, detection heads, losses, rotated NMS, AP evaluation and training.
//! Filled by the detection-core and RG-Attn issues.
