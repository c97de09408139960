//! PointPillar encoder: pillar feature net (linear + batch norm + ReLU +
//! max over each pillar's points), scatter to the BEV canvas with
//! `index_add`, and a strided BEV backbone whose levels are upsampled and
//! concatenated into F_bev [B, C1, H1, W1].

use crate::config::ModelConfig;
use crate::layers::{ConvBnRelu, LevelUp};
use crate::pillars::{POINT_FEATURES, PillarBatch};
use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::{BatchNorm, Linear, VarBuilder};

/// A pillar batch as tensors.
#[derive(Debug, Clone)]
pub struct PillarTensors {
    /// [num_points, 10]
    pub features: Tensor,
    /// [num_pillars * slots] u32 rows into the features plus one zero row.
    pub gather: Tensor,
    /// [num_pillars] u32 flat canvas cells.
    pub cells: Tensor,
    pub num_points: usize,
    pub num_pillars: usize,
    pub slots: usize,
    pub batch: usize,
}

impl PillarTensors {
    pub fn new(b: &PillarBatch, dev: &Device) -> Result<PillarTensors> {
        Ok(PillarTensors {
            features: Tensor::from_slice(&b.features, (b.num_points, POINT_FEATURES), dev)?,
            gather: Tensor::from_slice(&b.gather, b.gather.len(), dev)?,
            cells: Tensor::from_slice(&b.cells, b.cells.len(), dev)?,
            num_points: b.num_points,
            num_pillars: b.num_pillars,
            slots: b.slots,
            batch: b.batch,
        })
    }
}

/// The pillar feature net and scatter: points -> BEV pseudo-image [B, C, H, W].
#[derive(Debug, Clone)]
pub struct PillarFeatureNet {
    linear: Linear,
    bn: BatchNorm,
    channels: usize,
    height: usize,
    width: usize,
}

impl PillarFeatureNet {
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<PillarFeatureNet> {
        Ok(PillarFeatureNet {
            linear: candle_nn::linear_no_bias(POINT_FEATURES, cfg.pfn_channels, vb.pp("linear"))?,
            bn: candle_nn::batch_norm(cfg.pfn_channels, 1e-3, vb.pp("bn"))?,
            channels: cfg.pfn_channels,
            height: cfg.grid.height(),
            width: cfg.grid.width(),
        })
    }

    pub fn forward_t(&self, p: &PillarTensors, train: bool) -> Result<Tensor> {
        let dev = p.features.device();
        let cells = p.batch * self.height * self.width;
        let canvas = Tensor::zeros((cells, self.channels), DType::F32, dev)?;
        // Batch norm needs two points to have a variance; fewer means an empty scene.
        let canvas = if p.num_points < 2 || p.num_pillars == 0 {
            canvas
        } else {
            let f = if crate::layers::folds(train) {
                // Inference: the batch norm folded into the linear layer.
                let (scale, shift) = crate::layers::bn_affine(&self.bn)?;
                let w = self.linear.weight().broadcast_mul(&scale.reshape(((), 1))?)?;
                p.features
                    .matmul(&w.t()?)?
                    .broadcast_add(&shift.reshape((1, ()))?)?
                    .relu()?
            } else {
                crate::layers::batch_norm_t(&self.bn, &self.linear.forward(&p.features)?, train, true)?
            };
            // Empty slots select a zero row; after ReLU every value is >= 0, so it never wins the max.
            let f = Tensor::cat(&[&f, &Tensor::zeros((1, self.channels), DType::F32, dev)?], 0)?;
            let per_pillar = f
                .index_select(&p.gather, 0)?
                .reshape((p.num_pillars, p.slots, self.channels))?
                .max(1)?;
            canvas.index_add(&p.cells, &per_pillar, 0)?
        };
        canvas
            .reshape((p.batch, self.height, self.width, self.channels))?
            .permute((0, 3, 1, 2))?
            .contiguous()
    }
}

/// The BEV backbone: strided levels, each upsampled back to the first
/// level's resolution and concatenated.
#[derive(Debug, Clone)]
pub struct BevBackbone {
    levels: Vec<Vec<ConvBnRelu>>,
    ups: Vec<LevelUp>,
}

impl BevBackbone {
    /// Levels plus the upsample-and-concatenate neck (single-agent models).
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<BevBackbone> {
        let mut b = Self::encoder(cfg, vb.clone())?;
        b.ups = LevelUp::for_levels(&cfg.levels, cfg.up_channels, &vb)?;
        Ok(b)
    }

    /// The strided levels only: the per-agent encoder of the pyramid
    /// architectures, whose neck runs after fusion (same variable names as
    /// [`BevBackbone::new`], so single-agent weights initialise it).
    pub fn encoder(cfg: &ModelConfig, vb: VarBuilder) -> Result<BevBackbone> {
        let mut levels = Vec::new();
        let mut cin = cfg.pfn_channels;
        for (i, l) in cfg.levels.iter().enumerate() {
            let vbl = vb.pp(format!("level{i}"));
            let mut convs = vec![ConvBnRelu::new(cin, l.channels, 3, l.stride, vbl.pp("conv0"))?];
            for k in 1..l.blocks {
                convs.push(ConvBnRelu::new(
                    l.channels,
                    l.channels,
                    3,
                    1,
                    vbl.pp(format!("conv{k}")),
                )?);
            }
            levels.push(convs);
            cin = l.channels;
        }
        Ok(BevBackbone {
            levels,
            ups: Vec::new(),
        })
    }

    pub fn num_levels(&self) -> usize {
        self.levels.len()
    }

    /// Level `i` alone: its input is level i-1's output (the PFN canvas for 0).
    pub fn level_t(&self, i: usize, x: &Tensor, train: bool) -> Result<Tensor> {
        let mut x = x.clone();
        for c in &self.levels[i] {
            x = c.forward_t(&x, train)?;
        }
        Ok(x)
    }

    /// The neck: every level upsampled to level 0's resolution, concatenated.
    pub fn neck_t(&self, feats: &[Tensor], train: bool) -> Result<Tensor> {
        if self.ups.is_empty() {
            candle_core::bail!("this backbone was built as an encoder only (no neck)");
        }
        let ups = feats
            .iter()
            .zip(&self.ups)
            .map(|(f, u)| u.forward_t(f, train))
            .collect::<Result<Vec<_>>>()?;
        Tensor::cat(&ups, 1)
    }

    /// The per-level features (before upsampling) and F_bev.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<(Vec<Tensor>, Tensor)> {
        let mut feats: Vec<Tensor> = Vec::new();
        for i in 0..self.levels.len() {
            let input = feats.last().unwrap_or(x);
            let y = self.level_t(i, input, train)?;
            feats.push(y);
        }
        let bev = self.neck_t(&feats, train)?;
        Ok((feats, bev))
    }
}
