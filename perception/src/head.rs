//! Anchor head: 1x1 convs for class logits, box deltas and direction bins,
//! the loss that trains them, and the post-processing that turns them into
//! boxes (decode, score threshold, rotated NMS, range filter).

use crate::anchors::{Targets, decode};
use crate::boxes::{Box3, Detection};
use crate::config::{ANCHOR_YAWS, BOX_CODE, DIR_BINS, ModelConfig};
use crate::losses::{cross_entropy_sum, focal_loss_sum, sin_difference, smooth_l1_sum};
use crate::nms::rotated_nms;
use candle_core::{DType, Result, Tensor};
use candle_nn::{Linear, VarBuilder};

/// Loss weights and parameters (the reference's).
pub const FOCAL_ALPHA: f64 = 0.25;
pub const FOCAL_GAMMA: f64 = 2.0;
pub const SMOOTH_L1_BETA: f64 = 1.0 / 9.0;
pub const REG_WEIGHT: f64 = 2.0;
pub const DIR_WEIGHT: f64 = 0.4;
/// Candidates kept before NMS.
pub const PRE_NMS: usize = 1000;

/// The head's outputs, flattened to anchor order (row, column, yaw).
#[derive(Debug, Clone)]
pub struct HeadOutput {
    /// [B, M] class logits.
    pub cls: Tensor,
    /// [B, M, 7] box deltas.
    pub reg: Tensor,
    /// [B, M, 2] direction logits.
    pub dir: Tensor,
}

/// 1x1 convolutions on F_bev, as linear layers over its cells.
#[derive(Debug, Clone)]
pub struct AnchorHead {
    cls: Linear,
    reg: Linear,
    dir: Linear,
}

impl AnchorHead {
    pub fn new(cin: usize, vb: VarBuilder) -> Result<AnchorHead> {
        let a = ANCHOR_YAWS.len();
        // Class bias starts at a prior of 1% positive, as focal-loss training expects.
        let prior = -((1.0f64 - 0.01) / 0.01).ln();
        let cls_w = vb
            .pp("cls")
            .get_with_hints((a, cin), "weight", candle_nn::init::DEFAULT_KAIMING_NORMAL)?;
        let cls_b = vb.pp("cls").get_with_hints(a, "bias", candle_nn::Init::Const(prior))?;
        Ok(AnchorHead {
            cls: Linear::new(cls_w, Some(cls_b)),
            reg: candle_nn::linear(cin, a * BOX_CODE, vb.pp("reg"))?,
            dir: candle_nn::linear(cin, a * DIR_BINS, vb.pp("dir"))?,
        })
    }

    /// `bev` is [B, C, H, W]; cells flatten in (row, column) order.
    pub fn forward(&self, bev: &Tensor) -> Result<HeadOutput> {
        let b = bev.dim(0)?;
        // Each linear map over the cells, [B, cells, outputs]: already the
        // anchor order (row, column, yaw), without copying the map first.
        let cells_last = |lin: &Linear, k: usize| -> Result<Tensor> {
            let mut y = crate::layers::per_cell_product(bev, lin.weight())?;
            if let Some(bias) = lin.bias() {
                y = y.broadcast_add(bias)?;
            }
            if k == 1 {
                y.reshape((b, ()))
            } else {
                y.reshape((b, (), k))
            }
        };
        Ok(HeadOutput {
            cls: cells_last(&self.cls, 1)?,
            reg: cells_last(&self.reg, BOX_CODE)?,
            dir: cells_last(&self.dir, DIR_BINS)?,
        })
    }
}

/// The loss's parts, for logging.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LossParts {
    pub cls: f64,
    pub reg: f64,
    pub dir: f64,
    pub positives: usize,
}

/// Focal classification + smooth-L1 (sin-difference yaw) + direction CE,
/// each normalised by the number of positives in the batch.
pub fn detection_loss(out: &HeadOutput, targets: &[Targets]) -> Result<(Tensor, LossParts)> {
    let dev = out.cls.device();
    let (b, m) = out.cls.dims2()?;
    let mut cls_t = vec![0f32; b * m];
    let mut cls_w = vec![0f32; b * m];
    let mut pos_idx = Vec::new();
    let mut reg_t = Vec::new();
    let mut dir_t = Vec::new();
    for (s, t) in targets.iter().enumerate() {
        for (i, &l) in t.labels.iter().enumerate() {
            if l >= 0 {
                cls_w[s * m + i] = 1.0;
                cls_t[s * m + i] = l as f32;
            }
        }
        for (i, code, dir) in &t.positives {
            pos_idx.push((s * m + i) as u32);
            reg_t.extend(code.iter().map(|&v| v as f32));
            dir_t.push(*dir as u32);
        }
    }
    let npos = pos_idx.len();
    let norm = npos.max(1) as f64;
    let cls_logits = out.cls.flatten_all()?;
    let cls = (focal_loss_sum(
        &cls_logits,
        &Tensor::from_vec(cls_t, b * m, dev)?,
        &Tensor::from_vec(cls_w, b * m, dev)?,
        FOCAL_ALPHA,
        FOCAL_GAMMA,
    )? / norm)?;
    if npos == 0 {
        let v = cls.to_scalar::<f32>()? as f64;
        return Ok((
            cls,
            LossParts {
                cls: v,
                ..Default::default()
            },
        ));
    }
    let idx = Tensor::from_vec(pos_idx, npos, dev)?;
    let reg_pred = out.reg.reshape((b * m, BOX_CODE))?.index_select(&idx, 0)?;
    let reg_tgt = Tensor::from_vec(reg_t, (npos, BOX_CODE), dev)?;
    let (p, t) = sin_difference(&reg_pred, &reg_tgt)?;
    let reg = (smooth_l1_sum(&p, &t, SMOOTH_L1_BETA)? * (REG_WEIGHT / norm))?;
    let dir_pred = out.dir.reshape((b * m, DIR_BINS))?.index_select(&idx, 0)?;
    let dir = (cross_entropy_sum(&dir_pred, &Tensor::from_vec(dir_t, npos, dev)?)? * (DIR_WEIGHT / norm))?;
    let parts = LossParts {
        cls: cls.to_scalar::<f32>()? as f64,
        reg: reg.to_scalar::<f32>()? as f64,
        dir: dir.to_scalar::<f32>()? as f64,
        positives: npos,
    };
    Ok((((cls + reg)? + dir)?, parts))
}

/// Turns one batch of head outputs into detections per sample.
pub fn postprocess(cfg: &ModelConfig, anchors: &[Box3], out: &HeadOutput) -> Result<Vec<Vec<Detection>>> {
    let scores: Vec<Vec<f32>> = candle_nn::ops::sigmoid(&out.cls)?.to_dtype(DType::F32)?.to_vec2()?;
    let reg: Vec<Vec<Vec<f32>>> = out.reg.to_vec3()?;
    let dir: Vec<Vec<Vec<f32>>> = out.dir.to_vec3()?;
    let mut all = Vec::with_capacity(scores.len());
    for (s, sc) in scores.iter().enumerate() {
        let mut cand: Vec<(usize, f32)> = sc
            .iter()
            .enumerate()
            .filter(|(_, v)| (**v as f64) > cfg.score_threshold)
            .map(|(i, v)| (i, *v))
            .collect();
        cand.sort_by(|a, b| b.1.total_cmp(&a.1));
        cand.truncate(PRE_NMS);
        let dets = cand
            .into_iter()
            .map(|(i, score)| {
                let d: [f64; BOX_CODE] = std::array::from_fn(|k| reg[s][i][k] as f64);
                let bin = if dir[s][i][1] > dir[s][i][0] { 1 } else { 0 };
                Detection {
                    bbox: decode(&d, &anchors[i], bin),
                    score: score as f64,
                }
            })
            .filter(|d| cfg.grid.contains(d.bbox.x, d.bbox.y) && d.bbox.l.is_finite())
            .collect();
        all.push(rotated_nms(dets, cfg.nms_iou, cfg.max_detections));
    }
    Ok(all)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Module};
    use candle_nn::VarMap;

    #[test]
    fn outputs_are_each_cells_linear_maps_in_anchor_order() {
        let dev = Device::Cpu;
        let vars = VarMap::new();
        let head = AnchorHead::new(5, VarBuilder::from_varmap(&vars, DType::F32, &dev)).unwrap();
        let (b, h, w) = (2, 3, 7);
        let bev = Tensor::randn(0f32, 1.0, (b, 5, h, w), &dev).unwrap();
        let out = head.forward(&bev).unwrap();
        let a = ANCHOR_YAWS.len();
        assert_eq!(out.cls.dims(), &[b, h * w * a]);
        assert_eq!(out.reg.dims(), &[b, h * w * a, BOX_CODE]);
        assert_eq!(out.dir.dims(), &[b, h * w * a, DIR_BINS]);
        // The reference: the linear layers on the cells in (row, column) order.
        let cells = bev
            .permute((0, 2, 3, 1))
            .unwrap()
            .contiguous()
            .unwrap()
            .reshape((b * h * w, 5))
            .unwrap();
        let diff = |got: &Tensor, lin: &Linear| {
            let want = lin.forward(&cells).unwrap().reshape(got.shape()).unwrap();
            crate::test_support::max_abs_diff(got, &want)
        };
        assert!(diff(&out.cls, &head.cls) < 1e-5);
        assert!(diff(&out.reg, &head.reg) < 1e-5);
        assert!(diff(&out.dir, &head.dir) < 1e-5);
    }
}
