//! Building blocks of the encoders, on NCHW maps.
//!
//! candle's CPU `conv_transpose2d` is a direct kernel several times slower
//! than `conv2d` (../shared/notes/candle-0.11.md), so the kernel = stride
//! transposed convolution used for upsampling is written as a matmul
//! followed by a pixel shuffle, which runs forward and backward through the
//! multi-threaded gemm.

use candle_core::{ModuleT, Result, Tensor};
use candle_nn::{BatchNorm, Init, VarBuilder};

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
        self.bn
            .forward_t(&crate::fast_conv::forward(&self.conv, x)?, train)?
            .relu()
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
        let (b, c, h, w) = x.dims4()?;
        let f = self.factor;
        x.permute((0, 2, 3, 1))?
            .contiguous()?
            .reshape((b * h * w, c))?
            .matmul(&self.weight.t()?)?
            .reshape((b, h, w, f, f, self.cout))?
            .permute((0, 5, 1, 3, 2, 4))?
            .contiguous()?
            .reshape((b, self.cout, h * f, w * f))
    }

    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.bn.forward_t(&self.upsample(x)?, train)?.relu()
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
        let diff = (ours - want)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(diff < 1e-4, "{diff}");
    }
}
