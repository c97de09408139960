//! Building blocks of the encoders, on NCHW maps.
//!
//! candle's CPU `conv_transpose2d` is a direct kernel several times slower
//! than `conv2d` (../shared/notes/candle-0.11.md), so the kernel = stride
//! transposed convolution used for upsampling is written as a matmul
//! followed by a pixel shuffle, which runs forward and backward through the
//! multi-threaded gemm.

use crate::fast_conv::{Kernels, kernels};
use candle_core::{ModuleT, Result, Tensor};
use candle_nn::{BatchNorm, Init, VarBuilder};

/// `weight` [K, C] applied to every cell of `x` [B, C, H, W] (a 1x1
/// convolution without bias), channels-last: [B, H*W, K]. The map goes to
/// the matrix product as a transposed view (the gemm reads it with its
/// strides) instead of being copied to channels-last first: candle's
/// strided copy of the C-channel map cost about as much as the product.
/// The heads, the occupancy logits and the learned upsampling apply their
/// per-cell linear maps this way.
pub fn per_cell_product(x: &Tensor, weight: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    // The weight copied per sample (it is small): with a broadcast one
    // (batch stride 0) candle 0.11 multiplies all samples as one matrix,
    // which is wrong for the transposed view of the map (../shared/notes/candle-0.11.md).
    x.reshape((b, c, h * w))?
        .transpose(1, 2)?
        .matmul(&weight.t()?.broadcast_left(b)?.contiguous()?)
}

/// Batch norm at inference (running statistics) is an affine map per
/// channel, `scale x + shift`; folded into the linear map before it, the
/// kernel's output-channel rows are scaled and only the shift is left to
/// add. Returns (scale, shift), [C] each.
pub fn bn_affine(bn: &BatchNorm) -> Result<(Tensor, Tensor)> {
    let std = (bn.running_var().detach() + bn.eps())?.sqrt()?;
    let mean = bn.running_mean().detach();
    match bn.weight_and_bias() {
        Some((w, b)) => {
            let scale = w.broadcast_div(&std)?;
            let shift = (b - (mean * &scale)?)?;
            Ok((scale, shift))
        }
        None => {
            let scale = std.recip()?;
            let shift = (mean * &scale)?.neg()?;
            Ok((scale, shift))
        }
    }
}

/// `conv` followed by inference-mode `bn`, as one convolution with the
/// batch norm folded into its kernel; returns it and the per-channel shift
/// still to add ([1, C, 1, 1]).
pub fn fold_conv_bn(conv: &candle_nn::Conv2d, bn: &BatchNorm) -> Result<(candle_nn::Conv2d, Tensor)> {
    let (scale, shift) = bn_affine(bn)?;
    let c = scale.elem_count();
    let weight = conv.weight().broadcast_mul(&scale.reshape((c, 1, 1, 1))?)?;
    let bias = match conv.bias() {
        Some(b) => ((b * &scale)? + &shift)?,
        None => shift,
    };
    Ok((
        candle_nn::Conv2d::new(weight, None, *conv.config()),
        bias.reshape((1, c, 1, 1))?,
    ))
}

/// Whether a pass folds batch norm into the convolutions: at inference on
/// the fast kernels (the candle path stays the unfused reference).
pub(crate) fn folds(train: bool) -> bool {
    !train && kernels() == Kernels::Fast
}

/// `bn` on `x`, then ReLU when `relu`: in training on the fast kernels the
/// fused op (`fast_bn`), otherwise candle's batch norm (running statistics
/// at inference; the models fold those into the kernel before it where
/// they can).
pub fn batch_norm_t(bn: &BatchNorm, x: &Tensor, train: bool, relu: bool) -> Result<Tensor> {
    if train && kernels() == Kernels::Fast {
        return crate::fast_bn::batch_norm_train(x, bn, relu);
    }
    let y = bn.forward_t(x, train)?;
    if relu { y.relu() } else { Ok(y) }
}

/// Convolution (k x k, stride s, same padding, no bias) + batch norm + ReLU
/// on NCHW maps (the convolution on `fast_conv`'s selected path).
#[derive(Debug, Clone)]
pub struct ConvBnRelu {
    conv: candle_nn::Conv2d,
    bn: BatchNorm,
}

impl ConvBnRelu {
    pub fn new(cin: usize, cout: usize, k: usize, stride: usize, vb: VarBuilder) -> Result<ConvBnRelu> {
        let cfg = candle_nn::Conv2dConfig {
            padding: k / 2,
            stride,
            ..Default::default()
        };
        Ok(ConvBnRelu {
            conv: candle_nn::conv2d_no_bias(cin, cout, k, cfg, vb.pp("conv"))?,
            bn: candle_nn::batch_norm(cout, 1e-3, vb.pp("bn"))?,
        })
    }

    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.forward_act(x, train, true)
    }

    /// The layer with the ReLU only when `relu` (a linear output layer
    /// otherwise, same parameters).
    pub fn forward_act(&self, x: &Tensor, train: bool, relu: bool) -> Result<Tensor> {
        if folds(train) {
            let (conv, shift) = fold_conv_bn(&self.conv, &self.bn)?;
            return crate::fast_conv::forward_bias_act(&conv, &shift, x, relu);
        }
        batch_norm_t(&self.bn, &crate::fast_conv::forward(&self.conv, x)?, train, relu)
    }
}

/// Learned upsampling by `factor` (a transposed convolution with kernel =
/// stride = factor, as a matmul and a pixel shuffle) + batch norm + ReLU.
#[derive(Debug, Clone)]
pub struct UpBnRelu {
    /// [factor*factor*Cout, Cin]
    weight: Tensor,
    bn: BatchNorm,
    factor: usize,
    cout: usize,
}

impl UpBnRelu {
    pub fn new(cin: usize, cout: usize, factor: usize, vb: VarBuilder) -> Result<UpBnRelu> {
        let weight = vb.pp("deconv").get_with_hints(
            (factor * factor * cout, cin),
            "weight",
            Init::Kaiming {
                dist: candle_nn::init::NormalOrUniform::Normal,
                fan: candle_nn::init::FanInOut::FanIn,
                non_linearity: candle_nn::init::NonLinearity::ReLU,
            },
        )?;
        Ok(UpBnRelu {
            weight,
            bn: candle_nn::batch_norm(cout, 1e-3, vb.pp("bn"))?,
            factor,
            cout,
        })
    }

    /// NCHW in, NCHW out.
    pub fn upsample(&self, x: &Tensor) -> Result<Tensor> {
        self.upsample_with(x, &self.weight)
    }

    /// [`Self::upsample`] with another weight of the same shape.
    fn upsample_with(&self, x: &Tensor, weight: &Tensor) -> Result<Tensor> {
        let (b, _, h, w) = x.dims4()?;
        let f = self.factor;
        // Rows (fy, fx, cout) per input cell, then each cell's f x f block
        // into place: (b, cout, h, fy, w, fx).
        per_cell_product(x, weight)?
            .reshape((b, h, w, f, f, self.cout))?
            .permute((0, 5, 1, 3, 2, 4))?
            .contiguous()?
            .reshape((b, self.cout, h * f, w * f))
    }

    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        if folds(train) {
            // Weight rows are (fy, fx, cout): each output channel's rows scaled.
            let (scale, shift) = bn_affine(&self.bn)?;
            let rows = scale.repeat(self.factor * self.factor)?.reshape(((), 1))?;
            let y = self.upsample_with(x, &self.weight.broadcast_mul(&rows)?)?;
            return y.broadcast_add(&shift.reshape((1, self.cout, 1, 1))?)?.relu();
        }
        batch_norm_t(&self.bn, &self.upsample(x)?, train, true)
    }
}

/// A pyramid level brought to the first level's resolution with `cout`
/// channels: a 1x1 conv when it is already there, learned upsampling otherwise.
#[derive(Debug, Clone)]
pub enum LevelUp {
    Same(ConvBnRelu),
    Up(UpBnRelu),
}

impl LevelUp {
    pub fn new(cin: usize, cout: usize, factor: usize, vb: VarBuilder) -> Result<LevelUp> {
        Ok(if factor == 1 {
            LevelUp::Same(ConvBnRelu::new(cin, cout, 1, 1, vb)?)
        } else {
            LevelUp::Up(UpBnRelu::new(cin, cout, factor, vb)?)
        })
    }

    /// One `LevelUp` per level, named `up<i>`, from the levels' strides.
    pub fn for_levels(levels: &[crate::config::LevelSpec], cout: usize, vb: &VarBuilder) -> Result<Vec<LevelUp>> {
        levels
            .iter()
            .zip(crate::config::cumulative_strides(levels))
            .enumerate()
            .map(|(i, (l, total))| LevelUp::new(l.channels, cout, total / levels[0].stride, vb.pp(format!("up{i}"))))
            .collect()
    }

    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        match self {
            LevelUp::Same(c) => c.forward_t(x, train),
            LevelUp::Up(c) => c.forward_t(x, train),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Module};
    use candle_nn::VarMap;

    /// A batch norm with running statistics and an affine part far from the identity.
    fn trained_bn(c: usize, vb: &VarBuilder, dev: &Device) -> BatchNorm {
        let r = |lo: f32, hi: f32| Tensor::rand(lo, hi, c, dev).unwrap();
        let _ = vb;
        BatchNorm::new(c, r(-1.0, 1.0), r(0.2, 3.0), r(0.5, 2.0), r(-0.5, 0.5), 1e-3).unwrap()
    }

    use crate::test_support::max_abs_diff as max_diff;

    /// The formula [`per_cell_product`] replaced: every cell's C channels
    /// copied to a row, times the weight's transpose, [B, H*W, K].
    fn per_cell_reference(x: &Tensor, weight: &Tensor) -> Tensor {
        let (b, c, h, w) = x.dims4().unwrap();
        x.permute((0, 2, 3, 1))
            .unwrap()
            .contiguous()
            .unwrap()
            .reshape((b * h * w, c))
            .unwrap()
            .matmul(&weight.t().unwrap())
            .unwrap()
            .reshape((b, h * w, ()))
            .unwrap()
    }

    #[test]
    fn per_cell_product_equals_the_channels_last_product_forward_and_gradients() {
        let dev = Device::Cpu;
        // Odd sizes, one output channel (the occupancy logits) to many, and
        // a map that is not contiguous (a narrowed view).
        for (b, c, k, h, w) in [(1, 7, 1, 5, 9), (2, 13, 6, 3, 11), (3, 4, 20, 8, 1)] {
            let x = candle_core::Var::randn(0f32, 1.0, (b, c, h, w + 2), &dev).unwrap();
            let weight = candle_core::Var::randn(0f32, 1.0, (k, c), &dev).unwrap();
            let view = x.narrow(3, 1, w).unwrap();
            let fast = per_cell_product(&view, &weight).unwrap();
            let reference = per_cell_reference(&view, &weight);
            assert_eq!(fast.dims(), &[b, h * w, k]);
            assert!(max_diff(&fast, &reference) < 1e-5, "{b} {c} {k} {h} {w}");
            // Gradients of a weighted sum (weights vary per element).
            let g = Tensor::randn(0f32, 1.0, (b, h * w, k), &dev).unwrap();
            let gf = (fast * &g).unwrap().sum_all().unwrap().backward().unwrap();
            let gr = (reference * &g).unwrap().sum_all().unwrap().backward().unwrap();
            for v in [x.as_tensor(), weight.as_tensor()] {
                let (a, r) = (gf.get(v).unwrap(), gr.get(v).unwrap());
                assert!(max_diff(a, r) < 1e-4, "{b} {c} {k} {h} {w}: {}", max_diff(a, r));
            }
        }
    }

    #[test]
    fn learned_upsampling_equals_its_channels_last_formula() {
        let dev = Device::Cpu;
        let vars = VarMap::new();
        let vb = VarBuilder::from_varmap(&vars, DType::F32, &dev);
        for (cin, cout, factor, h, w) in [(5, 3, 2, 3, 7), (4, 6, 4, 2, 5)] {
            let up = UpBnRelu::new(cin, cout, factor, vb.pp(format!("u{cin}{factor}"))).unwrap();
            let x = Tensor::randn(0f32, 1.0, (2, cin, h, w), &dev).unwrap();
            // The formula before: cells channels-last, then the pixel shuffle.
            let reference = x
                .permute((0, 2, 3, 1))
                .unwrap()
                .contiguous()
                .unwrap()
                .reshape((2 * h * w, cin))
                .unwrap()
                .matmul(&up.weight.t().unwrap())
                .unwrap()
                .reshape((2, h, w, factor, factor, cout))
                .unwrap()
                .permute((0, 5, 1, 3, 2, 4))
                .unwrap()
                .contiguous()
                .unwrap()
                .reshape((2, cout, h * factor, w * factor))
                .unwrap();
            let fast = up.upsample(&x).unwrap();
            assert!(max_diff(&fast, &reference) < 1e-5, "{cin} {cout} {factor}");
        }
    }

    #[test]
    fn folded_batch_norm_equals_conv_then_bn_at_inference() {
        let dev = Device::Cpu;
        let vars = VarMap::new();
        let vb = VarBuilder::from_varmap(&vars, DType::F32, &dev);
        for (cin, cout, k, stride, h, w) in [(3, 5, 3, 1, 9, 13), (4, 6, 3, 2, 10, 11), (6, 3, 1, 1, 7, 5)] {
            let mut layer = ConvBnRelu::new(cin, cout, k, stride, vb.pp(format!("c{cin}{k}"))).unwrap();
            layer.bn = trained_bn(cout, &vb, &dev);
            let x = Tensor::randn(0f32, 1.0, (2, cin, h, w), &dev).unwrap();
            let folded = layer.forward_t(&x, false).unwrap();
            let reference = layer
                .bn
                .forward_t(&layer.conv.forward(&x).unwrap(), false)
                .unwrap()
                .relu()
                .unwrap();
            assert!(max_diff(&folded, &reference) < 1e-4, "{:?}", (cin, cout, k, stride));
            // Training uses the batch statistics: never folded.
            assert!(max_diff(&layer.forward_t(&x, true).unwrap(), &folded) > 1e-2);
        }
        let mut up = UpBnRelu::new(3, 4, 2, vb.pp("up")).unwrap();
        up.bn = trained_bn(4, &vb, &dev);
        let x = Tensor::randn(0f32, 1.0, (1, 3, 3, 5), &dev).unwrap();
        let reference = up
            .bn
            .forward_t(&up.upsample(&x).unwrap(), false)
            .unwrap()
            .relu()
            .unwrap();
        assert!(max_diff(&up.forward_t(&x, false).unwrap(), &reference) < 1e-4);
    }

    #[test]
    fn pixel_shuffle_upsampling_matches_conv_transpose2d() {
        let dev = Device::Cpu;
        let vars = VarMap::new();
        let vb = VarBuilder::from_varmap(&vars, DType::F32, &dev);
        let up = UpBnRelu::new(3, 4, 2, vb).unwrap();
        let x = Tensor::randn(0f32, 1.0, (1, 3, 3, 5), &dev).unwrap();
        let ours = up.upsample(&x).unwrap();
        // weight [(fy, fx, cout), cin] -> candle's conv-transpose kernel [cin, cout, fy, fx].
        let w = up
            .weight
            .reshape((2, 2, 4, 3))
            .unwrap()
            .permute((3, 2, 0, 1))
            .unwrap()
            .contiguous()
            .unwrap();
        let ct = candle_nn::ConvTranspose2d::new(
            w,
            None,
            candle_nn::ConvTranspose2dConfig {
                stride: 2,
                ..Default::default()
            },
        );
        let want = ct.forward(&x).unwrap();
        assert_eq!(ours.dims(), want.dims());
        let diff = max_diff(&ours, &want);
        assert!(diff < 1e-4, "{diff}");
    }
}
