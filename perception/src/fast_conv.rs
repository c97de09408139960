//! A 2-D convolution that runs on the matrix multiply: im2col (a custom op,
//! forward and backward) followed by candle's multi-threaded gemm.
//!
//! candle 0.11's CPU `conv2d` uses its own tiled kernel, which reaches
//! 11-23% of the matmul peak on the backbone's shapes, and its backward
//! goes through the direct `conv_transpose2d` kernel, slower still
//! (docs/benchmarks.md, "Where the time goes"). Here the input is unfolded
//! into columns `[B, C k k, H_out W_out]`, the kernel `[C_out, C k k]`
//! multiplies them (one batched gemm), and autograd does the rest: the
//! matmul's backward is two gemms, the unfolding's backward folds the
//! column gradient back (`Col2Im`, a scatter-add).
//!
//! [`Kernels`] picks this path or candle's for every convolution of the
//! models (`set_kernels`); the two agree within float rounding (tests
//! below, forward and gradients, odd sizes and strides).

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};
use rayon::prelude::*;
use std::sync::atomic::{AtomicU8, Ordering};

/// Which implementation the models' convolutions use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Kernels {
    /// candle's own `conv2d` (the reference).
    Candle,
    /// im2col + gemm ([`conv2d`]).
    Fast,
}

static KERNELS: AtomicU8 = AtomicU8::new(0);

/// Sets the convolution path for the whole process.
pub fn set_kernels(k: Kernels) {
    KERNELS.store(
        match k {
            Kernels::Candle => 1,
            Kernels::Fast => 0,
        },
        Ordering::Relaxed,
    );
}

impl Kernels {
    /// The name `--kernels` takes and reports print.
    pub fn name(self) -> &'static str {
        match self {
            Kernels::Candle => "candle",
            Kernels::Fast => "fast",
        }
    }
}

/// The convolution path in use (default [`Kernels::Fast`]).
pub fn kernels() -> Kernels {
    match KERNELS.load(Ordering::Relaxed) {
        1 => Kernels::Candle,
        _ => Kernels::Fast,
    }
}

/// Geometry of one convolution's unfolding.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Unfold {
    c: usize,
    h: usize,
    w: usize,
    k: usize,
    stride: usize,
    pad: usize,
}

impl Unfold {
    fn out(&self) -> (usize, usize) {
        (
            (self.h + 2 * self.pad - self.k) / self.stride + 1,
            (self.w + 2 * self.pad - self.k) / self.stride + 1,
        )
    }

    /// Calls `f(column offset, input offset, n)` for every run of `n`
    /// consecutive output columns of channel `c` (rows `c k k ..`) whose
    /// input lies inside the image (padding contributes zeros): input
    /// offsets advance by `stride` along a run, column offsets by 1.
    fn runs(&self, c: usize, mut f: impl FnMut(usize, usize, usize)) {
        let (ho, wo) = self.out();
        let l = ho * wo;
        let (s, p) = (self.stride as isize, self.pad as isize);
        for ky in 0..self.k {
            for kx in 0..self.k {
                let row = ((c * self.k + ky) * self.k + kx) * l;
                // Output columns whose input column ox s + kx - p is inside [0, w).
                let lo = ((p - kx as isize).max(0) + s - 1) / s;
                let hi = ((self.w as isize - 1 + p - kx as isize).div_euclid(s) + 1).clamp(0, wo as isize);
                if lo >= hi {
                    continue;
                }
                for oy in 0..ho {
                    let iy = (oy * self.stride + ky) as isize - p;
                    if iy < 0 || iy >= self.h as isize {
                        continue;
                    }
                    let ix0 = (lo * s + kx as isize - p) as usize;
                    f(
                        row + oy * wo + lo as usize,
                        (c * self.h + iy as usize) * self.w + ix0,
                        (hi - lo) as usize,
                    );
                }
            }
        }
    }
}

fn f32_slice<'a>(op: &str, s: &'a CpuStorage, l: &Layout) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        candle_core::bail!("{op}: only f32 is supported");
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("{op}: the input {:?} must be contiguous", l.shape()),
    }
}

/// [B, C, H, W] -> [B, C k k, H_out W_out].
struct Im2Col(Unfold);

impl CustomOp1 for Im2Col {
    fn name(&self) -> &'static str {
        "im2col"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let u = self.0;
        let x = f32_slice("im2col", s, l)?;
        let b = l.shape().dims()[0];
        let (ho, wo) = u.out();
        let (rows, cols) = (u.c * u.k * u.k, ho * wo);
        let per_in = u.c * u.h * u.w;
        let mut out = vec![0f32; b * rows * cols];
        let per_c = u.k * u.k * cols;
        // Every (sample, channel) fills its own rows: in parallel.
        out.par_chunks_mut(per_c).enumerate().for_each(|(j, o)| {
            let (n, c) = (j / u.c, j % u.c);
            let xi = &x[n * per_in..(n + 1) * per_in];
            let base = c * per_c;
            u.runs(c, |dst, src, len| {
                let o = &mut o[dst - base..dst - base + len];
                if u.stride == 1 {
                    o.copy_from_slice(&xi[src..src + len]);
                } else {
                    o.iter_mut().enumerate().for_each(|(i, v)| *v = xi[src + i * u.stride]);
                }
            });
        });
        Ok((CpuStorage::F32(out), Shape::from((b, rows, cols))))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(grad.contiguous()?.apply_op1_no_bwd(&Col2Im(self.0))?))
    }
}

/// [B, C k k, H_out W_out] -> [B, C, H, W], summing the columns that read the same input.
struct Col2Im(Unfold);

impl CustomOp1 for Col2Im {
    fn name(&self) -> &'static str {
        "col2im"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let u = self.0;
        let g = f32_slice("col2im", s, l)?;
        let b = l.shape().dims()[0];
        let (ho, wo) = u.out();
        let per_col = u.c * u.k * u.k * ho * wo;
        let per_in = u.c * u.h * u.w;
        let mut out = vec![0f32; b * per_in];
        let plane = u.h * u.w;
        // Every (sample, channel) sums into its own input plane: in parallel.
        out.par_chunks_mut(plane).enumerate().for_each(|(j, o)| {
            let (n, c) = (j / u.c, j % u.c);
            let gi = &g[n * per_col..(n + 1) * per_col];
            let base = c * plane;
            u.runs(c, |col, dst, len| {
                for i in 0..len {
                    o[dst - base + i * u.stride] += gi[col + i];
                }
            });
        });
        Ok((CpuStorage::F32(out), Shape::from((b, u.c, u.h, u.w))))
    }
}

/// A k x k convolution without bias, `x` [B, C, H, W] (f32), `weight`
/// [C_out, C, k, k], square stride and zero padding: im2col + gemm. Other
/// dtypes, non-square kernels or a dilation go to candle's `conv2d`.
pub fn conv2d(x: &Tensor, weight: &Tensor, stride: usize, padding: usize) -> Result<Tensor> {
    let (c_out, c_in, kh, kw) = weight.dims4()?;
    let (b, c, h, w) = x.dims4()?;
    if x.dtype() != candle_core::DType::F32 || kh != kw || c != c_in || h + 2 * padding < kh || w + 2 * padding < kw {
        return x.conv2d(weight, padding, stride, 1, 1);
    }
    let u = Unfold {
        c,
        h,
        w,
        k: kh,
        stride,
        pad: padding,
    };
    let (ho, wo) = u.out();
    let cols = x.contiguous()?.apply_op1(Im2Col(u))?;
    let kernel = weight.reshape((c_out, c * kh * kw))?;
    kernel.broadcast_matmul(&cols)?.reshape((b, c_out, ho, wo))
}

/// A candle `Conv2d` module's forward on the selected path (bias added when it has one).
pub fn forward(conv: &candle_nn::Conv2d, x: &Tensor) -> Result<Tensor> {
    use candle_core::Module;
    let cfg = conv.config();
    let (_, _, kh, kw) = conv.weight().dims4()?;
    // candle's 1x1, stride-1 convolution is already a plain gemm.
    let pointwise = kh == 1 && kw == 1 && cfg.stride == 1 && cfg.padding == 0;
    if kernels() == Kernels::Candle || pointwise || cfg.dilation != 1 || cfg.groups != 1 {
        return conv.forward(x);
    }
    let y = conv2d(x, conv.weight(), cfg.stride, cfg.padding)?;
    match conv.bias() {
        None => Ok(y),
        Some(b) => y.broadcast_add(&b.reshape((1, b.elem_count(), 1, 1))?),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar()
            .unwrap()
    }

    #[test]
    fn im2col_gemm_equals_candles_conv2d_forward_and_gradients() {
        let dev = Device::Cpu;
        // (batch, c_in, c_out, h, w, k, stride, padding): odd sizes, strides,
        // 1x1 and 5x5 kernels (candle's own backward fails when a strided
        // convolution has one odd and one even side, so the reference
        // cases avoid that; the fast path has no such limit).
        let cases = [
            (2, 3, 5, 9, 13, 3, 1, 1),
            (1, 4, 6, 10, 12, 3, 2, 1),
            (3, 2, 4, 7, 7, 5, 1, 2),
            (2, 6, 3, 8, 6, 1, 1, 0),
            (1, 5, 7, 11, 11, 3, 3, 0),
        ];
        for (b, ci, co, h, w, k, s, p) in cases {
            let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (b, ci, h, w), &dev).unwrap()).unwrap();
            let wt = Var::from_tensor(&Tensor::randn(0f32, 0.3, (co, ci, k, k), &dev).unwrap()).unwrap();
            let fast = conv2d(x.as_tensor(), wt.as_tensor(), s, p).unwrap();
            let reference = x.as_tensor().conv2d(wt.as_tensor(), p, s, 1, 1).unwrap();
            assert_eq!(fast.dims(), reference.dims());
            assert!(
                max_diff(&fast, &reference) < 1e-4,
                "forward {:?}",
                (b, ci, co, h, w, k, s, p)
            );
            // The same upstream gradient through both paths.
            let g = Tensor::randn(0f32, 1.0, fast.dims(), &dev).unwrap();
            let gf = (fast * &g).unwrap().sum_all().unwrap().backward().unwrap();
            let gr = (reference * &g).unwrap().sum_all().unwrap().backward().unwrap();
            for v in [&x, &wt] {
                let (a, r) = (gf.get(v).unwrap(), gr.get(v).unwrap());
                assert!(max_diff(a, r) < 1e-3, "gradient {:?}", (b, ci, co, h, w, k, s, p));
            }
        }
    }

    #[test]
    fn other_shapes_and_dtypes_fall_back_or_fail_with_the_op_named() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (1, 2, 5, 5), &dev)
            .unwrap()
            .to_dtype(candle_core::DType::F64)
            .unwrap();
        let w = Tensor::randn(0f32, 1.0, (3, 2, 3, 3), &dev)
            .unwrap()
            .to_dtype(candle_core::DType::F64)
            .unwrap();
        // f64 goes to candle's conv2d.
        assert_eq!(conv2d(&x, &w, 1, 1).unwrap().dims(), &[1, 3, 5, 5]);
        let bad = Im2Col(Unfold {
            c: 2,
            h: 5,
            w: 5,
            k: 3,
            stride: 1,
            pad: 1,
        });
        let err = x.apply_op1_no_bwd(&bad).unwrap_err().to_string();
        assert!(err.contains("im2col: only f32"), "{err}");
    }
}
