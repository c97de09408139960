//! The camera encoder, trained from scratch: a small ResNet-style CNN
//! (strided conv + residual block per stage), a 1x1 projection to C2
//! channels and a bilinear resize to F_cam [C2, H2, W2]. The column head is
//! its auxiliary objective until fusion exists: for each of the W2 image
//! columns, is the nearest sizeable object a vehicle, a distractor or
//! nothing. That is exactly the per-column evidence RG-Attn later attends to.

use crate::config::CameraSpec;
use crate::layers::ConvBnRelu;
use crate::sample::CameraRecord;
use crate::sampler::{BilinearSampler, Border};
use candle_core::{D, DType, Device, Module, Result, Tensor};
use candle_nn::{BatchNorm, Linear, VarBuilder};

/// Column classes of the auxiliary head.
pub const COLUMN_CLASSES: usize = 3;

/// conv-bn-relu, conv-bn, plus the input, ReLU.
#[derive(Debug, Clone)]
struct ResBlock {
    a: ConvBnRelu,
    conv: candle_nn::Conv2d,
    bn: BatchNorm,
}

impl ResBlock {
    fn new(c: usize, vb: VarBuilder) -> Result<ResBlock> {
        let cfg = candle_nn::Conv2dConfig {
            padding: 1,
            ..Default::default()
        };
        Ok(ResBlock {
            a: ConvBnRelu::new(c, c, 3, 1, vb.pp("a"))?,
            conv: candle_nn::conv2d_no_bias(c, c, 3, cfg, vb.pp("b").pp("conv"))?,
            bn: candle_nn::batch_norm(c, 1e-3, vb.pp("b").pp("bn"))?,
        })
    }

    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let a = self.a.forward_t(x, train)?;
        let y = if crate::layers::folds(train) {
            // Inference: the batch norm folded into the convolution.
            let (conv, shift) = crate::layers::fold_conv_bn(&self.conv, &self.bn)?;
            crate::fast_conv::forward_bias_act(&conv, &shift, &a, false)?
        } else {
            crate::layers::batch_norm_t(&self.bn, &crate::fast_conv::forward(&self.conv, &a)?, train, false)?
        };
        (y + x)?.relu()
    }
}

/// Image -> F_cam.
#[derive(Debug, Clone)]
pub struct CameraEncoder {
    pub spec: CameraSpec,
    stages: Vec<(ConvBnRelu, ResBlock)>,
    proj: candle_nn::Conv2d,
    resize: BilinearSampler,
}

impl CameraEncoder {
    pub fn new(spec: &CameraSpec, vb: VarBuilder) -> Result<CameraEncoder> {
        let mut stages = Vec::new();
        let mut cin = 3;
        for (i, &w) in spec.widths.iter().enumerate() {
            let v = vb.pp(format!("stage{i}"));
            stages.push((
                ConvBnRelu::new(cin, w, 3, 2, v.pp("down"))?,
                ResBlock::new(w, v.pp("res"))?,
            ));
            cin = w;
        }
        let proj = candle_nn::conv2d(cin, spec.c2, 1, Default::default(), vb.pp("proj"))?;
        let s = 1usize << spec.widths.len();
        let (fh, fw) = (spec.image_h / s, spec.image_w / s);
        // align_corners resize of the stride-8 map to (H2, W2).
        let pos: Vec<[f64; 2]> = (0..spec.h2)
            .flat_map(|i| {
                (0..spec.w2).map(move |j| {
                    [
                        j as f64 * (fw - 1) as f64 / (spec.w2.max(2) - 1) as f64,
                        i as f64 * (fh - 1) as f64 / (spec.h2.max(2) - 1) as f64,
                    ]
                })
            })
            .collect();
        let resize = BilinearSampler::new(fh, fw, &pos, Border::Clamp, vb.device())?;
        Ok(CameraEncoder {
            spec: *spec,
            stages,
            proj,
            resize,
        })
    }

    /// Images [B, 3, image_h, image_w] (values roughly in [-0.5, 0.5]) -> F_cam [B, C2, H2, W2].
    pub fn forward_t(&self, images: &Tensor, train: bool) -> Result<Tensor> {
        let mut x = images.clone();
        for (down, res) in &self.stages {
            x = res.forward_t(&down.forward_t(&x, train)?, train)?;
        }
        let x = self.proj.forward(&x)?;
        let (b, c, _, _) = x.dims4()?;
        self.resize.sample_nchw(&x)?.reshape((b, c, self.spec.h2, self.spec.w2))
    }
}

/// The auxiliary per-column classifier on F_cam.
#[derive(Debug, Clone)]
pub struct ColumnHead {
    linear: Linear,
}

impl ColumnHead {
    pub fn new(c2: usize, vb: VarBuilder) -> Result<ColumnHead> {
        Ok(ColumnHead {
            linear: candle_nn::linear(2 * c2, COLUMN_CLASSES, vb.pp("linear"))?,
        })
    }

    /// F_cam [B, C2, H2, W2] -> logits [B * W2, 3] (mean and max over rows per column).
    pub fn forward(&self, fcam: &Tensor) -> Result<Tensor> {
        let (b, c, _, w) = fcam.dims4()?;
        let pooled = Tensor::cat(&[fcam.mean(2)?, fcam.max(2)?], 1)?; // [B, 2C, W]
        self.linear
            .forward(&pooled.permute((0, 2, 1))?.contiguous()?.reshape((b * w, 2 * c))?)
    }
}

/// A camera record's image as a [3, H, W] tensor in [-0.5, 0.5], bilinearly
/// resized to the encoder's input size when the camera differs.
pub fn image_tensor(cam: &CameraRecord, spec: &CameraSpec, dev: &Device) -> Result<Option<Tensor>> {
    let Some(rgb) = &cam.rgb else { return Ok(None) };
    let (w, h) = (cam.width as usize, cam.height as usize);
    let planar: Vec<f32> = (0..3)
        .flat_map(|ch| (0..h * w).map(move |i| rgb[i * 3 + ch] as f32 / 255.0 - 0.5))
        .collect();
    let t = Tensor::from_vec(planar, (1, 3, h, w), dev)?;
    if (w, h) == (spec.image_w, spec.image_h) {
        return Ok(Some(t.squeeze(0)?));
    }
    let pos: Vec<[f64; 2]> = (0..spec.image_h)
        .flat_map(|i| {
            (0..spec.image_w).map(move |j| {
                [
                    (j as f64 + 0.5) * w as f64 / spec.image_w as f64 - 0.5,
                    (i as f64 + 0.5) * h as f64 / spec.image_h as f64 - 0.5,
                ]
            })
        })
        .collect();
    let s = BilinearSampler::new(h, w, &pos, Border::Clamp, dev)?;
    Ok(Some(s.sample_nchw(&t)?.reshape((3, spec.image_h, spec.image_w))?))
}

/// The W2 column labels of a camera record (each bin takes its centre column's label).
pub fn column_targets(cam: &CameraRecord, w2: usize) -> Option<Vec<u32>> {
    let labels = cam.column_labels.as_ref()?;
    let w = labels.len();
    Some(
        (0..w2)
            .map(|j| labels[((j * w + w / 2) / w2).min(w - 1)] as u32)
            .collect(),
    )
}

/// Cross-entropy of the column head and its accuracy on a batch.
pub fn column_loss(logits: &Tensor, targets: &[u32]) -> Result<(Tensor, f64)> {
    let t = Tensor::from_slice(targets, targets.len(), logits.device())?;
    let loss = (crate::losses::cross_entropy_sum(logits, &t)? / targets.len().max(1) as f64)?;
    let pred: Vec<u32> = logits.argmax(D::Minus1)?.to_dtype(DType::U32)?.to_vec1()?;
    let correct = pred.iter().zip(targets).filter(|(a, b)| a == b).count();
    Ok((loss, correct as f64 / targets.len().max(1) as f64))
}
