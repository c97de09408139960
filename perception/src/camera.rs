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

/// Where F_cam's columns look in the camera image: column `c` at the image
/// coordinate `u = first + step * c` (pixel p spans [p, p + 1), the pinhole
/// model's coordinate), so RG-Attn's sector gives each column the bearing of
/// the pixels it was computed from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ColumnPlacement {
    pub first: f64,
    pub step: f64,
}

impl ColumnPlacement {
    /// `w2` columns spread evenly over [0, width - 1]: how the models trained
    /// before the receptive-field placement were built (column `c` at
    /// `c (W - 1) / (W2 - 1)`, up to 7 px from what the encoder computed it
    /// from at the right edge of a 320 px image).
    pub fn image_span(width: f64, w2: usize) -> ColumnPlacement {
        ColumnPlacement {
            first: 0.0,
            step: (width - 1.0) / (w2.max(2) - 1) as f64,
        }
    }

    /// The centres of the encoder's receptive fields, for a camera `width`
    /// pixels wide and `w2` F_cam columns. Each 3x3 stride-2 stage with
    /// padding 1 centres output j on input pixel 2j, so column j of the
    /// stride-2^n map sits on encoder pixel 2^n j; F_cam column c is
    /// resampled (align corners) from map column c (fw - 1) / (W2 - 1); an
    /// encoder pixel q is the camera's pixel (q + 0.5) width / image_w - 0.5
    /// (the bilinear resize of [`image_tensor`]), whose centre is at u + 0.5.
    pub fn receptive_field(spec: &CameraSpec, width: f64, w2: usize) -> ColumnPlacement {
        let s = (1usize << spec.widths.len()) as f64;
        let fw = (spec.image_w >> spec.widths.len()) as f64;
        let scale = width / spec.image_w as f64;
        ColumnPlacement {
            first: 0.5 * scale,
            step: s * (fw - 1.0) / (w2.max(2) - 1) as f64 * scale,
        }
    }

    /// The placement after averaging every `pool` neighbouring columns (the
    /// coarser RG-Attn sites of prgaf): each pooled column sits at the mean
    /// of the columns it averages.
    pub fn pooled(self, pool: usize) -> ColumnPlacement {
        let p = pool.max(1) as f64;
        ColumnPlacement {
            first: self.first + self.step * (p - 1.0) / 2.0,
            step: self.step * p,
        }
    }

    /// Image coordinate of column `c` (fractional columns interpolate).
    pub fn u(&self, c: f64) -> f64 {
        self.first + self.step * c
    }

    /// The (fractional) column at image coordinate `u`.
    pub fn column(&self, u: f64) -> f64 {
        (u - self.first) / self.step
    }
}

/// How a model places F_cam's columns in the image (a weight file's
/// `camera_columns` metadata; files without it were trained with
/// [`ColumnRule::ImageSpan`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ColumnRule {
    /// [`ColumnPlacement::image_span`] (files written before the fix).
    ImageSpan,
    /// [`ColumnPlacement::receptive_field`] (every model trained since).
    #[default]
    ReceptiveField,
}

impl ColumnRule {
    /// The weight-file metadata key.
    pub const METADATA_KEY: &'static str = "camera_columns";

    pub fn name(self) -> &'static str {
        match self {
            ColumnRule::ImageSpan => "image_span",
            ColumnRule::ReceptiveField => "receptive_field",
        }
    }

    pub fn parse(s: &str) -> Option<ColumnRule> {
        [ColumnRule::ImageSpan, ColumnRule::ReceptiveField]
            .into_iter()
            .find(|r| r.name() == s)
    }

    /// The placement of `w2` columns of F_cam pooled by `pool` (so `w2 /
    /// pool` columns) for a camera `width` pixels wide.
    pub fn placement(self, spec: &CameraSpec, width: f64, w2: usize, pool: usize) -> ColumnPlacement {
        match self {
            ColumnRule::ImageSpan => ColumnPlacement::image_span(width, w2 / pool.max(1)),
            ColumnRule::ReceptiveField => ColumnPlacement::receptive_field(spec, width, w2).pooled(pool),
        }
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

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;
    use candle_nn::VarMap;

    /// The encoder made linear and symmetric (every kernel weight 0.1,
    /// batch norms identity, no bias): F_cam column c is then a symmetric
    /// blur of the image around the centre of its receptive field, so the
    /// response-weighted mean image column of each interior F_cam column is
    /// exactly where `receptive_field` says it sits.
    #[test]
    fn receptive_field_placement_is_where_the_encoder_looks() {
        let dev = Device::Cpu;
        let spec = CameraSpec {
            image_w: 160,
            image_h: 8,
            widths: [2, 2, 2],
            c2: 2,
            h2: 2,
            w2: 26,
        };
        let vars = VarMap::new();
        let enc = CameraEncoder::new(&spec, VarBuilder::from_varmap(&vars, DType::F32, &dev)).unwrap();
        for (name, v) in vars.data().lock().unwrap().iter() {
            let value = if name.ends_with("running_var") || name.ends_with("bn.weight") {
                1.0
            } else if name.ends_with("running_mean") || name.ends_with("bias") {
                0.0
            } else {
                0.1
            };
            v.set(&v.as_tensor().ones_like().unwrap().affine(value, 0.0).unwrap())
                .unwrap();
        }
        // One image per pixel column p, lit in that column only.
        let w = spec.image_w;
        let mut imgs = vec![0f32; w * 3 * spec.image_h * w];
        for p in 0..w {
            for ch in 0..3 {
                for r in 0..spec.image_h {
                    imgs[((p * 3 + ch) * spec.image_h + r) * w + p] = 1.0;
                }
            }
        }
        let x = Tensor::from_vec(imgs, (w, 3, spec.image_h, w), &dev).unwrap();
        // [p, W2]: F_cam column c's response to column p (summed over channels and rows).
        let resp: Vec<Vec<f32>> = enc
            .forward_t(&x, false)
            .unwrap()
            .sum((1, 2))
            .unwrap()
            .to_vec2()
            .unwrap();
        let place = ColumnPlacement::receptive_field(&spec, w as f64, spec.w2);
        // The receptive field reaches 35 px from its centre: columns whose
        // field lies inside the image.
        let (mut checked, mut worst_old) = (0, 0f64);
        for c in 0..spec.w2 {
            let centre = place.u(c as f64) - 0.5; // pixel index of the centre
            if centre < 36.0 || centre > (w - 37) as f64 {
                continue;
            }
            let (mut num, mut den) = (0f64, 0f64);
            for (p, row) in resp.iter().enumerate() {
                num += p as f64 * row[c] as f64;
                den += row[c] as f64;
            }
            assert!(den > 0.0);
            assert!(
                (num / den - centre).abs() < 1e-3,
                "column {c}: looks at {} not {centre}",
                num / den
            );
            // The image-span placement misses by pixels here.
            let old = ColumnPlacement::image_span(w as f64, spec.w2).u(c as f64);
            worst_old = worst_old.max((num / den - old).abs());
            checked += 1;
        }
        assert!(checked >= 10, "{checked} interior columns");
        assert!(worst_old > 2.0, "{worst_old}");
    }

    #[test]
    fn placements_pool_and_invert() {
        let spec = crate::config::ModelConfig::cpu().camera;
        let rf = ColumnPlacement::receptive_field(&spec, 320.0, 64);
        // 320 px, 3 stages: map columns 0..39 centred on pixels 0, 8, .., 312.
        assert_eq!(rf.u(0.0), 0.5);
        assert!((rf.u(63.0) - 312.5).abs() < 1e-9);
        let old = ColumnRule::ImageSpan.placement(&spec, 320.0, 64, 1);
        assert_eq!((old.u(0.0), old.u(63.0)), (0.0, 319.0));
        // Averaging 4 columns: the mean of their positions.
        let p4 = ColumnRule::ReceptiveField.placement(&spec, 320.0, 64, 4);
        assert!((p4.u(1.0) - (4..8).map(|c| rf.u(c as f64)).sum::<f64>() / 4.0).abs() < 1e-9);
        assert!((p4.column(p4.u(7.25)) - 7.25).abs() < 1e-9);
        // A camera 640 px wide (images resized to 320): coordinates double.
        let wide = ColumnPlacement::receptive_field(&spec, 640.0, 64);
        assert!((wide.u(10.0) - 2.0 * rf.u(10.0)).abs() < 1e-9);
        assert_eq!(ColumnRule::parse("image_span"), Some(ColumnRule::ImageSpan));
        assert_eq!(ColumnRule::parse("nope"), None);
    }
}
