//! Batch norm in training (batch statistics), optionally followed by ReLU,
//! as one custom op forward and one backward.
//!
//! candle's `BatchNorm::forward_train` is a chain of tensor ops (a
//! transposed copy, two means, a subtraction, a square, a division, the
//! affine part, the transpose back) and autograd runs the backward of each:
//! about twenty passes over the map, each with its own allocation, which
//! made element-wise work and page zeroing the largest kinds of a training
//! step after the gemm (docs/benchmarks.md, "Where the time goes"). Here the
//! forward is two reads of the input (mean, then the centred variance) and
//! one write, the backward two reads and one write, all parallel over
//! blocks of (sample, channel) planes.
//!
//! The arithmetic is the same as candle's: the map is normalised with the
//! biased batch variance, and the running statistics move by the batch
//! norm's momentum, the variance's by its unbiased `n / (n - 1)` form
//! (`candle_nn::BatchNorm::forward_train`). Tests below compare forward,
//! all three gradients and the running statistics with candle's path.

use crate::fast_conv::f32_slice;
use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor, Var};
use candle_nn::BatchNorm;

/// Elements per parallel task (whole planes of one (sample, channel)).
const TASK_FLOATS: usize = 1 << 16;

/// A map seen as `planes` (sample, channel) planes of `plane` values each,
/// channel `p % channels` for plane `p`.
#[derive(Debug, Clone, Copy)]
struct Planes {
    channels: usize,
    plane: usize,
    planes: usize,
}

impl Planes {
    fn of(shape: &Shape) -> Result<Planes> {
        let dims = shape.dims();
        if dims.len() < 2 {
            candle_core::bail!("batch norm: the input {shape:?} needs a batch and a channel dimension");
        }
        let (b, c) = (dims[0], dims[1]);
        Ok(Planes {
            channels: c,
            plane: dims[2..].iter().product(),
            planes: b * c,
        })
    }

    /// Values per channel: the statistics' sample count.
    fn per_channel(&self) -> usize {
        self.planes / self.channels.max(1) * self.plane
    }

    /// A plane's length as a chunk size (at least 1).
    fn chunk(&self) -> usize {
        self.plane.max(1)
    }

    /// Planes per parallel task.
    fn planes_per_task(&self) -> usize {
        (TASK_FLOATS / self.chunk()).max(1)
    }

    /// Per-channel sums of `f(plane index, plane values)` over every plane
    /// (plane `p` starts at `p * chunk()`), in parallel over tasks, reduced
    /// in task order (deterministic).
    fn channel_sums<const K: usize>(&self, x: &[f32], f: impl Fn(usize, &[f32]) -> [f64; K] + Sync) -> Vec<[f64; K]> {
        let per_task = self.planes_per_task();
        let partial: Vec<Vec<[f64; K]>> =
            crate::parallel::map(x.chunks(per_task * self.chunk()).enumerate(), |(t, block)| {
                let mut acc = vec![[0f64; K]; self.channels];
                for (i, plane) in block.chunks(self.chunk()).enumerate() {
                    let p = t * per_task + i;
                    let s = f(p, plane);
                    let a = &mut acc[p % self.channels];
                    for k in 0..K {
                        a[k] += s[k];
                    }
                }
                acc
            });
        let mut total = vec![[0f64; K]; self.channels];
        for acc in partial {
            for (t, a) in total.iter_mut().zip(acc) {
                for k in 0..K {
                    t[k] += a[k];
                }
            }
        }
        total
    }

    /// Calls `f(plane index, offset of its first value, its values in
    /// out)` for every plane of `out`, in parallel over tasks.
    fn for_each_plane_mut(&self, out: &mut [f32], f: impl Fn(usize, usize, &mut [f32]) + Sync) {
        let per_task = self.planes_per_task();
        crate::parallel::for_each(out.chunks_mut(per_task * self.chunk()).enumerate(), |(t, block)| {
            for (i, plane) in block.chunks_mut(self.chunk()).enumerate() {
                let p = t * per_task + i;
                f(p, p * self.chunk(), plane);
            }
        });
    }
}

/// Per-channel mean and biased variance of a map, [2, C] (no gradient).
struct ChannelStats;

impl CustomOp1 for ChannelStats {
    fn name(&self) -> &'static str {
        "batch-norm-stats"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice("batch-norm-stats", s, l)?;
        let p = Planes::of(l.shape())?;
        let n = p.per_channel() as f64;
        let sums = p.channel_sums(x, |_, v| [v.iter().map(|&a| a as f64).sum()]);
        let mean: Vec<f64> = sums.iter().map(|s| s[0] / n).collect();
        // Two passes: the centred sum of squares does not cancel.
        let sq = p.channel_sums(x, |j, v| {
            let m = mean[j % p.channels];
            [v.iter().map(|&a| (a as f64 - m).powi(2)).sum()]
        });
        let mut out: Vec<f32> = mean.iter().map(|&m| m as f32).collect();
        out.extend(sq.iter().map(|s| (s[0] / n) as f32));
        Ok((CpuStorage::F32(out), Shape::from((2, p.channels))))
    }
}

/// The normalised, scaled and shifted value of one element (and the ReLU).
#[inline]
fn normalise(v: f32, mean: f32, scale: f32, shift: f32, relu: bool) -> f32 {
    let y = (v - mean) * scale + shift;
    if relu { y.max(0.0) } else { y }
}

/// The forward op on (x, gamma, beta) with the batch's statistics fixed.
struct BnTrain {
    mean: Vec<f32>,
    invstd: Vec<f32>,
    relu: bool,
}

impl CustomOp3 for BnTrain {
    fn name(&self) -> &'static str {
        "batch-norm-train"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice("batch-norm-train", s1, l1)?;
        let gamma = f32_slice("batch-norm-train", s2, l2)?;
        let beta = f32_slice("batch-norm-train", s3, l3)?;
        let p = Planes::of(l1.shape())?;
        let scale: Vec<f32> = gamma.iter().zip(&self.invstd).map(|(g, i)| g * i).collect();
        let mut out = vec![0f32; x.len()];
        p.for_each_plane_mut(&mut out, |j, start, o| {
            let c = j % p.channels;
            let (m, sc, sh) = (self.mean[c], scale[c], beta[c]);
            for (y, &v) in o.iter_mut().zip(&x[start..]) {
                *y = normalise(v, m, sc, sh, self.relu);
            }
        });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        beta: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let n = x.elem_count();
        let c = self.mean.len();
        let back = BnTrainGrad {
            mean: self.mean.clone(),
            invstd: self.invstd.clone(),
            gamma: gamma.to_vec1::<f32>()?,
            beta: beta.to_vec1::<f32>()?,
            relu: self.relu,
        };
        let all = x.contiguous()?.apply_op2_no_bwd(&grad.contiguous()?, &back)?;
        let dx = all.narrow(0, 0, n)?.reshape(x.shape())?;
        let dgamma = all.narrow(0, n, c)?;
        let dbeta = all.narrow(0, n + c, c)?;
        Ok((Some(dx), Some(dgamma), Some(dbeta)))
    }
}

/// The backward on (x, dy): one flat tensor holding dx, then dgamma
/// and dbeta ([N + 2C]).
struct BnTrainGrad {
    mean: Vec<f32>,
    invstd: Vec<f32>,
    gamma: Vec<f32>,
    beta: Vec<f32>,
    relu: bool,
}

impl CustomOp2 for BnTrainGrad {
    fn name(&self) -> &'static str {
        "batch-norm-train-backward"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let name = "batch-norm-train-backward";
        let (x, dy) = (f32_slice(name, s1, l1)?, f32_slice(name, s2, l2)?);
        let p = Planes::of(l1.shape())?;
        let relu = self.relu;
        // The upstream gradient through the ReLU. candle's passes it where
        // the pre-activation is >= 0, and an output of 0 can be either
        // side, so the pre-activation is recomputed exactly as the forward
        // computed it (a channel constant over the batch with a zero shift
        // sits at exactly 0).
        let scale: Vec<f32> = self.gamma.iter().zip(&self.invstd).map(|(g, i)| g * i).collect();
        let pass = |e: usize, ch: usize, g: f32| {
            if relu && normalise(x[e], self.mean[ch], scale[ch], self.beta[ch], false) < 0.0 {
                0.0
            } else {
                g
            }
        };
        // Per channel: the sum of dy' and of dy' * xhat.
        let sums = p.channel_sums(x, |j, xs| {
            let (ch, start) = (j % p.channels, j * p.chunk());
            let (m, is) = (self.mean[ch], self.invstd[ch]);
            let (mut sd, mut sdx) = (0f64, 0f64);
            for (e, &v) in (start..).zip(xs) {
                let g = pass(e, ch, dy[e]) as f64;
                sd += g;
                sdx += g * ((v - m) * is) as f64;
            }
            [sd, sdx]
        });
        let n = p.per_channel() as f64;
        let mut out = vec![0f32; x.len() + 2 * p.channels];
        let (dx, dgb) = out.split_at_mut(x.len());
        p.for_each_plane_mut(dx, |j, start, o| {
            let ch = j % p.channels;
            let (m, is) = (self.mean[ch], self.invstd[ch]);
            let k = self.gamma[ch] * is;
            let mean_dy = (sums[ch][0] / n) as f32;
            let mean_dyx = (sums[ch][1] / n) as f32;
            for (e, d) in (start..).zip(o.iter_mut()) {
                let xhat = (x[e] - m) * is;
                *d = k * (pass(e, ch, dy[e]) - mean_dy - xhat * mean_dyx);
            }
        });
        for ch in 0..p.channels {
            dgb[ch] = sums[ch][1] as f32;
            dgb[p.channels + ch] = sums[ch][0] as f32;
        }
        Ok((CpuStorage::F32(out), Shape::from(x.len() + 2 * p.channels)))
    }
}

/// Whether [`batch_norm_train`] runs `bn` on `x` as one op: f32, an affine
/// batch norm, at least two values per channel (a variance). The op
/// subtracts the batch mean, as every batch norm here does
/// (`candle_nn::batch_norm`'s default `remove_mean`; candle 0.11 has no
/// getter to check it).
fn fused_takes(x: &Tensor, bn: &BatchNorm) -> bool {
    x.dtype() == DType::F32
        && x.rank() >= 2
        && bn.weight_and_bias().is_some()
        && Planes::of(x.shape()).is_ok_and(|p| p.per_channel() >= 2 && p.channels == bn.running_mean().elem_count())
}

/// Training-mode batch norm of `x` (channel dimension 1) with `bn`'s
/// affine parameters, then ReLU when `relu`; updates `bn`'s running
/// statistics exactly as candle's `forward_train` does. Inputs the fused
/// op does not take (another dtype, no affine part, a single value per
/// channel) run candle's batch norm.
pub fn batch_norm_train(x: &Tensor, bn: &BatchNorm, relu: bool) -> Result<Tensor> {
    use candle_core::ModuleT;
    if !fused_takes(x, bn) {
        let y = bn.forward_t(x, true)?;
        return if relu { y.relu() } else { Ok(y) };
    }
    let x = x.contiguous()?;
    let stats = x.apply_op1_no_bwd(&ChannelStats)?;
    let mean = stats.get(0)?;
    let var = stats.get(1)?;
    let invstd = (&var + bn.eps())?.sqrt()?.recip()?;
    let (gamma, beta) = bn.weight_and_bias().expect("checked by fused_takes");
    let op = BnTrain {
        mean: mean.to_vec1()?,
        invstd: invstd.to_vec1()?,
        relu,
    };
    let y = x.apply_op3(gamma, beta, op)?;
    // Running statistics, as candle moves them.
    let m = bn.momentum();
    let n = Planes::of(x.shape())?.per_channel() as f64;
    let running_mean = ((bn.running_mean() * (1.0 - m))? + (mean * m)?)?;
    let running_var = ((bn.running_var() * (1.0 - m))? + (var * (m * n / (n - 1.0)))?)?;
    Var::from_tensor(bn.running_mean())?.set(&running_mean)?;
    Var::from_tensor(bn.running_var())?.set(&running_var)?;
    Ok(y)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::{max_abs_diff as max_diff, relative_diff};
    use candle_core::{Device, ModuleT};

    /// Two batch norms with the same random affine part and running statistics.
    fn twin_bns(c: usize, dev: &Device) -> (BatchNorm, BatchNorm, [Var; 2]) {
        let r = |lo: f32, hi: f32| Tensor::rand(lo, hi, c, dev).unwrap();
        let (rm, rv) = (r(-1.0, 1.0), r(0.2, 3.0));
        let gamma = Var::from_tensor(&r(0.5, 2.0)).unwrap();
        let beta = Var::from_tensor(&r(-0.5, 0.5)).unwrap();
        let make = || {
            BatchNorm::new(
                c,
                rm.copy().unwrap(),
                rv.copy().unwrap(),
                gamma.as_tensor().clone(),
                beta.as_tensor().clone(),
                1e-3,
            )
            .unwrap()
        };
        (make(), make(), [gamma, beta])
    }

    #[test]
    fn fused_batch_norm_equals_candles_forward_gradients_and_running_statistics() {
        let dev = Device::Cpu;
        // Odd sizes, a rank-2 (points x channels) map, several tasks of
        // several planes each, planes larger than a task.
        for dims in [
            vec![2, 5, 7, 9],
            vec![3, 4, 1, 1],
            vec![37, 6],
            vec![8, 8, 40, 40],
            vec![1, 2, 300, 260],
            vec![1, 2, 3],
        ] {
            for relu in [false, true] {
                let c = dims[1];
                let (ours, reference, [gamma, beta]) = twin_bns(c, &dev);
                let x = Var::from_tensor(&(Tensor::randn(0f32, 2.0, dims.as_slice(), &dev).unwrap() + 0.7).unwrap())
                    .unwrap();
                let up = Tensor::randn(0f32, 1.0, dims.as_slice(), &dev).unwrap();
                let y = batch_norm_train(x.as_tensor(), &ours, relu).unwrap();
                let want = reference.forward_t(x.as_tensor(), true).unwrap();
                let want = if relu { want.relu().unwrap() } else { want };
                assert!(max_diff(&y, &want) < 1e-4, "{dims:?} relu {relu}: forward");
                let g_ours = (&y * &up).unwrap().sum_all().unwrap().backward().unwrap();
                let g_ref = (&want * &up).unwrap().sum_all().unwrap().backward().unwrap();
                for (name, v) in [
                    ("x", x.as_tensor()),
                    ("gamma", gamma.as_tensor()),
                    ("beta", beta.as_tensor()),
                ] {
                    let (a, b) = (g_ours.get(v).unwrap(), g_ref.get(v).unwrap());
                    let d = relative_diff(a, b);
                    assert!(d < 1e-4, "{dims:?} relu {relu}: gradient of {name} differs by {d}");
                }
                assert!(
                    max_diff(ours.running_mean(), reference.running_mean()) < 1e-5,
                    "{dims:?}"
                );
                assert!(max_diff(ours.running_var(), reference.running_var()) < 1e-4, "{dims:?}");
            }
        }
    }

    #[test]
    fn a_constant_channel_with_zero_shift_passes_the_gradient_as_candle_does() {
        // Variance 0 and beta 0: the pre-activation is exactly 0, where
        // candle's ReLU passes the gradient.
        let dev = Device::Cpu;
        let c = 3;
        let gamma = Var::from_tensor(&Tensor::ones(c, DType::F32, &dev).unwrap()).unwrap();
        let beta = Var::from_tensor(&Tensor::zeros(c, DType::F32, &dev).unwrap()).unwrap();
        let make = || {
            BatchNorm::new(
                c,
                Tensor::zeros(c, DType::F32, &dev).unwrap(),
                Tensor::ones(c, DType::F32, &dev).unwrap(),
                gamma.as_tensor().clone(),
                beta.as_tensor().clone(),
                1e-3,
            )
            .unwrap()
        };
        let (ours, reference) = (make(), make());
        let x = Var::from_tensor(&Tensor::full(0.25f32, (2, c, 4, 5), &dev).unwrap()).unwrap();
        let up = Tensor::randn(0f32, 1.0, (2, c, 4, 5), &dev).unwrap();
        let y = batch_norm_train(x.as_tensor(), &ours, true).unwrap();
        let want = reference.forward_t(x.as_tensor(), true).unwrap().relu().unwrap();
        assert!(max_diff(&y, &want) < 1e-6);
        let g_ours = (&y * &up).unwrap().sum_all().unwrap().backward().unwrap();
        let g_ref = (&want * &up).unwrap().sum_all().unwrap().backward().unwrap();
        let (a, b) = (
            g_ours.get(beta.as_tensor()).unwrap(),
            g_ref.get(beta.as_tensor()).unwrap(),
        );
        assert!(
            b.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap() > 0.1,
            "candle passes it"
        );
        assert!(max_diff(a, b) < 1e-4, "beta's gradient");
    }

    #[test]
    fn inputs_the_op_does_not_take_run_candles_batch_norm() {
        let dev = Device::Cpu;
        let (ours, reference, _) = twin_bns(3, &dev);
        // One value per channel: no variance; candle's path decides.
        let x = Tensor::randn(0f64, 1.0, (2, 3, 2, 2), &dev).unwrap();
        assert!(!fused_takes(&x, &ours), "f64 goes to candle");
        let one = Tensor::randn(0f32, 1.0, (1, 3), &dev).unwrap();
        assert!(!fused_takes(&one, &ours));
        let a = batch_norm_train(&one, &ours, false);
        let b = reference.forward_t(&one, true);
        assert_eq!(a.is_ok(), b.is_ok());
        let wrong = Tensor::randn(0f32, 1.0, (2, 4, 2, 2), &dev).unwrap();
        assert!(!fused_takes(&wrong, &ours), "channel count differs");
        assert!(batch_norm_train(&wrong, &ours, true).is_err());
    }
}
