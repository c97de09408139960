//! Model profiles as plain configuration: the same code builds the small
//! `cpu` detector that trains on two cores and the paper's shapes
//! (../shared/design.md section 5); nothing else differs between them.

use serde::{Deserialize, Serialize};

/// The pillar grid in the agent frame (level, origin on the ground under the agent).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GridSpec {
    pub x_min: f64,
    pub x_max: f64,
    pub y_min: f64,
    pub y_max: f64,
    /// Points outside [z_min, z_max] are ignored.
    pub z_min: f64,
    pub z_max: f64,
    /// Pillar edge length.
    pub cell_m: f64,
}

impl GridSpec {
    /// Cells along x (columns).
    pub fn width(&self) -> usize {
        ((self.x_max - self.x_min) / self.cell_m).round() as usize
    }
    /// Cells along y (rows).
    pub fn height(&self) -> usize {
        ((self.y_max - self.y_min) / self.cell_m).round() as usize
    }
    /// Whether a ground-plane point lies inside the grid.
    pub fn contains(&self, x: f64, y: f64) -> bool {
        x >= self.x_min && x < self.x_max && y >= self.y_min && y < self.y_max
    }
    /// Half the diagonal: the radius RG-Attn's sectors reach, and the crop
    /// radius that keeps every point a rotation augmentation can bring in.
    pub fn half_diagonal(&self) -> f64 {
        0.5 * (self.x_max - self.x_min).hypot(self.y_max - self.y_min)
    }
}

/// Each level's stride relative to the pillar grid (the product of the
/// strides up to and including it).
pub fn cumulative_strides(levels: &[LevelSpec]) -> Vec<usize> {
    let mut s = 1;
    levels
        .iter()
        .map(|l| {
            s *= l.stride;
            s
        })
        .collect()
}

/// One level of the BEV backbone: a strided 3x3 conv into `channels`, then
/// `blocks - 1` more 3x3 convs, each with batch norm and ReLU.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LevelSpec {
    pub channels: usize,
    pub blocks: usize,
    pub stride: usize,
}

/// The anchor box every head cell starts from (the reference's car).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AnchorSpec {
    pub l: f64,
    pub w: f64,
    pub h: f64,
    /// Centre height in the agent frame.
    pub z: f64,
    /// IoU above which an anchor is positive, below which negative.
    pub pos_iou: f64,
    pub neg_iou: f64,
}

/// The camera encoder's shapes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraSpec {
    /// Input image size the encoder expects (images are resized to it).
    pub image_w: usize,
    pub image_h: usize,
    /// Stem and stage widths of the small ResNet-style CNN.
    pub widths: [usize; 3],
    /// F_cam channels and size.
    pub c2: usize,
    pub h2: usize,
    pub w2: usize,
}

/// Everything that shapes a detector.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    pub profile: String,
    pub grid: GridSpec,
    pub max_points_per_pillar: usize,
    pub pfn_channels: usize,
    pub levels: Vec<LevelSpec>,
    /// Channels every level is upsampled to before the concat.
    pub up_channels: usize,
    pub anchor: AnchorSpec,
    pub camera: CameraSpec,
    /// Post-processing: score threshold, NMS IoU and the most boxes kept.
    pub score_threshold: f64,
    pub nms_iou: f64,
    pub max_detections: usize,
}

/// Anchor yaws per head cell (0 and 90 degrees).
pub const ANCHOR_YAWS: [f64; 2] = [0.0, std::f64::consts::FRAC_PI_2];
/// Box parameters regressed per anchor (dx, dy, dz, dl, dw, dh, dyaw).
pub const BOX_CODE: usize = 7;
/// Direction bins and their offset (the reference's pi/4).
pub const DIR_BINS: usize = 2;
pub const DIR_OFFSET: f64 = std::f64::consts::FRAC_PI_4;

impl ModelConfig {
    /// The default profile, sized to train on 2 CPU cores in under an hour:
    /// 0.8 m pillars over 102.4 x 51.2 m (BEV 128 x 64), head at full resolution.
    pub fn cpu() -> ModelConfig {
        ModelConfig {
            profile: "cpu".into(),
            grid: GridSpec {
                x_min: -51.2,
                x_max: 51.2,
                y_min: -25.6,
                y_max: 25.6,
                z_min: -1.0,
                z_max: 4.0,
                cell_m: 0.8,
            },
            max_points_per_pillar: 32,
            pfn_channels: 32,
            levels: vec![
                LevelSpec {
                    channels: 32,
                    blocks: 2,
                    stride: 1,
                },
                LevelSpec {
                    channels: 64,
                    blocks: 2,
                    stride: 2,
                },
                LevelSpec {
                    channels: 128,
                    blocks: 2,
                    stride: 2,
                },
            ],
            up_channels: 32,
            anchor: Self::car_anchor(),
            camera: CameraSpec {
                image_w: 320,
                image_h: 240,
                widths: [16, 32, 64],
                c2: 8,
                h2: 24,
                w2: 64,
            },
            score_threshold: 0.2,
            nms_iou: 0.05,
            max_detections: 100,
        }
    }

    /// The paper's shapes: 0.4 m pillars over 204.8 x 102.4 m (scatter
    /// 64 x 256 x 512), levels of [3, 5, 8] blocks with [64, 128, 256]
    /// channels, the first strided, so F_bev is 128 x 256; camera 8 x 144 x 256.
    pub fn paper() -> ModelConfig {
        ModelConfig {
            profile: "paper".into(),
            grid: GridSpec {
                x_min: -102.4,
                x_max: 102.4,
                y_min: -51.2,
                y_max: 51.2,
                z_min: -1.6,
                z_max: 3.4,
                cell_m: 0.4,
            },
            max_points_per_pillar: 32,
            pfn_channels: 64,
            levels: vec![
                LevelSpec {
                    channels: 64,
                    blocks: 3,
                    stride: 2,
                },
                LevelSpec {
                    channels: 128,
                    blocks: 5,
                    stride: 2,
                },
                LevelSpec {
                    channels: 256,
                    blocks: 8,
                    stride: 2,
                },
            ],
            up_channels: 128,
            anchor: Self::car_anchor(),
            camera: CameraSpec {
                image_w: 512,
                image_h: 288,
                widths: [64, 128, 256],
                c2: 8,
                h2: 144,
                w2: 256,
            },
            score_threshold: 0.2,
            nms_iou: 0.05,
            max_detections: 1000,
        }
    }

    /// A tiny profile for tests and smoke runs: 64 x 32 pillars, two thin
    /// levels, an 8-channel camera stem. Same code paths as `cpu`.
    pub fn tiny() -> ModelConfig {
        let mut c = Self::cpu();
        c.profile = "tiny".into();
        c.grid.x_min = -25.6;
        c.grid.x_max = 25.6;
        c.grid.y_min = -12.8;
        c.grid.y_max = 12.8;
        c.pfn_channels = 16;
        c.levels = vec![
            LevelSpec {
                channels: 16,
                blocks: 1,
                stride: 1,
            },
            LevelSpec {
                channels: 32,
                blocks: 1,
                stride: 2,
            },
        ];
        c.up_channels = 16;
        c.camera.widths = [8, 8, 16];
        c.camera.c2 = 4;
        c.camera.h2 = 8;
        c.camera.w2 = 16;
        c
    }

    fn car_anchor() -> AnchorSpec {
        AnchorSpec {
            l: 3.9,
            w: 1.6,
            h: 1.56,
            z: 0.78,
            pos_iou: 0.6,
            neg_iou: 0.45,
        }
    }

    /// The profile by name.
    pub fn by_name(name: &str) -> Option<ModelConfig> {
        match name {
            "cpu" => Some(Self::cpu()),
            "paper" => Some(Self::paper()),
            "tiny" => Some(Self::tiny()),
            _ => None,
        }
    }

    /// Head resolution (rows, columns): the first level's output.
    pub fn head_shape(&self) -> (usize, usize) {
        let s = self.levels[0].stride;
        (self.grid.height() / s, self.grid.width() / s)
    }

    /// Head cell edge length in metres.
    pub fn head_cell_m(&self) -> f64 {
        self.grid.cell_m * self.levels[0].stride as f64
    }

    /// Channels of F_bev, the concat of every upsampled level.
    pub fn bev_channels(&self) -> usize {
        self.up_channels * self.levels.len()
    }
}
