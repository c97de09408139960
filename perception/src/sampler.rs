//! A differentiable bilinear sampler with precomputed corner indices and
//! weights (candle has no `grid_sample`). When the sampling positions are
//! fixed by geometry (a pose warp, a polar sector) the indices and weights
//! are computed once and reused every forward pass.
//!
//! On the fast kernels (`fast_conv::kernels`) sampling is one custom op,
//! the four weighted corner reads of every position in a single pass (the
//! NCHW form reads each channel plane in place, no channels-last copy), and
//! its backward scatters the gradient back with the same weights. candle's
//! reference path (four `index_select`s, weights and sums, whose backward
//! is `index_add`) is what the tests compare it with.

use crate::fast_conv::{Kernels, f32_slice, kernels};
use candle_core::{CpuStorage, CustomOp1, Device, Layout, Result, Shape, Tensor};
use std::sync::Arc;

/// What happens to samples that fall outside the source map.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Border {
    /// Corners outside the map contribute zero.
    Zeros,
    /// Positions are clamped into the map (grid_sample's "border").
    Clamp,
}

/// Bilinear sampling of an [H, W] map at fixed positions.
#[derive(Debug, Clone)]
pub struct BilinearSampler {
    /// Four corner indices per position into the flattened map (row * W + column).
    idx: [Tensor; 4],
    /// Four [N, 1] corner weights (zero for corners outside the map).
    weights: [Tensor; 4],
    /// The same corners for the fused op: per position, four (index, weight).
    corners: Arc<Corners>,
    pub positions: usize,
    pub src_h: usize,
    pub src_w: usize,
}

/// Every position's four corner indices and weights.
#[derive(Debug)]
struct Corners {
    idx: Vec<[u32; 4]>,
    w: Vec<[f32; 4]>,
    /// Cells of the source map.
    cells: usize,
}

/// Channels-last [cells, C] -> [N, C] (`planes: false`) or planes
/// [B, C, cells] -> [B, C, N] (`planes: true`).
struct Gather {
    corners: Arc<Corners>,
    planes: bool,
}

/// The transpose of [`Gather`]: [N, C] -> [cells, C] or [B, C, N] -> [B, C, cells],
/// each value added into its four corners with their weights.
struct Scatter {
    corners: Arc<Corners>,
    planes: bool,
}

impl CustomOp1 for Gather {
    fn name(&self) -> &'static str {
        "bilinear-gather"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice("bilinear-gather", s, l)?;
        let k = &self.corners;
        let n = k.idx.len();
        let dims = l.shape().dims();
        if self.planes {
            let planes = x.len() / k.cells;
            let mut out = vec![0f32; planes * n];
            crate::parallel::for_each(out.chunks_mut(n).zip(x.chunks(k.cells)), |(o, p)| {
                for ((v, i), w) in o.iter_mut().zip(&k.idx).zip(&k.w) {
                    *v = w[0] * p[i[0] as usize]
                        + w[1] * p[i[1] as usize]
                        + w[2] * p[i[2] as usize]
                        + w[3] * p[i[3] as usize];
                }
            });
            let mut shape = dims[..dims.len() - 1].to_vec();
            shape.push(n);
            Ok((CpuStorage::F32(out), Shape::from(shape)))
        } else {
            let c = dims[1];
            let mut out = vec![0f32; n * c];
            // Blocks of about 16k values per task (one task per row would
            // hand out tens of thousands of tiny items).
            let per_task = (1usize << 14).div_ceil(c.max(1));
            crate::parallel::for_each(out.chunks_mut((per_task * c).max(1)).enumerate(), |(t, block)| {
                for (r, o) in block.chunks_mut(c).enumerate() {
                    let j = t * per_task + r;
                    for q in 0..4 {
                        let (i, w) = (k.idx[j][q] as usize, k.w[j][q]);
                        if w != 0.0 {
                            o.iter_mut().zip(&x[i * c..(i + 1) * c]).for_each(|(v, a)| *v += w * a);
                        }
                    }
                }
            });
            Ok((CpuStorage::F32(out), Shape::from((n, c))))
        }
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let back = Scatter {
            corners: self.corners.clone(),
            planes: self.planes,
        };
        Ok(Some(grad.contiguous()?.apply_op1_no_bwd(&back)?))
    }
}

impl CustomOp1 for Scatter {
    fn name(&self) -> &'static str {
        "bilinear-scatter"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = f32_slice("bilinear-scatter", s, l)?;
        let k = &self.corners;
        let n = k.idx.len();
        let dims = l.shape().dims();
        if self.planes {
            let planes = g.len() / n;
            let mut out = vec![0f32; planes * k.cells];
            crate::parallel::for_each(out.chunks_mut(k.cells).zip(g.chunks(n)), |(o, gp)| {
                for ((v, i), w) in gp.iter().zip(&k.idx).zip(&k.w) {
                    for q in 0..4 {
                        o[i[q] as usize] += w[q] * v;
                    }
                }
            });
            let mut shape = dims[..dims.len() - 1].to_vec();
            shape.push(k.cells);
            Ok((CpuStorage::F32(out), Shape::from(shape)))
        } else {
            let c = dims[1];
            let mut out = vec![0f32; k.cells * c];
            for (j, gr) in g.chunks(c).enumerate() {
                for q in 0..4 {
                    let (i, w) = (k.idx[j][q] as usize, k.w[j][q]);
                    if w != 0.0 {
                        out[i * c..(i + 1) * c]
                            .iter_mut()
                            .zip(gr)
                            .for_each(|(v, a)| *v += w * a);
                    }
                }
            }
            Ok((CpuStorage::F32(out), Shape::from((k.cells, c))))
        }
    }
}

impl BilinearSampler {
    /// Positions are continuous (column, row) pixel coordinates where pixel
    /// centres sit at integers (align_corners=True convention).
    pub fn new(
        src_h: usize,
        src_w: usize,
        positions: &[[f64; 2]],
        border: Border,
        dev: &Device,
    ) -> Result<BilinearSampler> {
        let n = positions.len();
        let mut idx: [Vec<u32>; 4] = std::array::from_fn(|_| Vec::with_capacity(n));
        let mut wts: [Vec<f32>; 4] = std::array::from_fn(|_| Vec::with_capacity(n));
        let (hf, wf) = ((src_h - 1) as f64, (src_w - 1) as f64);
        for &[u, v] in positions {
            let (u, v) = match border {
                Border::Clamp => (u.clamp(0.0, wf), v.clamp(0.0, hf)),
                Border::Zeros => (u, v),
            };
            let (u0, v0) = (u.floor(), v.floor());
            let (fu, fv) = (u - u0, v - v0);
            let corners = [
                (u0, v0, (1.0 - fu) * (1.0 - fv)),
                (u0 + 1.0, v0, fu * (1.0 - fv)),
                (u0, v0 + 1.0, (1.0 - fu) * fv),
                (u0 + 1.0, v0 + 1.0, fu * fv),
            ];
            for (k, (cu, cv, w)) in corners.into_iter().enumerate() {
                let inside = u.is_finite() && v.is_finite() && cu >= 0.0 && cv >= 0.0 && cu <= wf && cv <= hf;
                if inside {
                    idx[k].push((cv as usize * src_w + cu as usize) as u32);
                    wts[k].push(w as f32);
                } else {
                    idx[k].push(0);
                    wts[k].push(0.0);
                }
            }
        }
        let mk_i = |v: &Vec<u32>| Tensor::from_slice(v, n, dev);
        let mk_w = |v: &Vec<f32>| Tensor::from_slice(v, (n, 1), dev);
        let corners = Arc::new(Corners {
            idx: (0..n).map(|j| [idx[0][j], idx[1][j], idx[2][j], idx[3][j]]).collect(),
            w: (0..n).map(|j| [wts[0][j], wts[1][j], wts[2][j], wts[3][j]]).collect(),
            cells: src_h * src_w,
        });
        Ok(BilinearSampler {
            corners,
            idx: [mk_i(&idx[0])?, mk_i(&idx[1])?, mk_i(&idx[2])?, mk_i(&idx[3])?],
            weights: [mk_w(&wts[0])?, mk_w(&wts[1])?, mk_w(&wts[2])?, mk_w(&wts[3])?],
            positions: n,
            src_h,
            src_w,
        })
    }

    /// Samples a channels-last flattened map [H*W, C] -> [N, C].
    pub fn sample_flat(&self, map: &Tensor) -> Result<Tensor> {
        match map.dims() {
            &[cells, _] if cells == self.src_h * self.src_w => {}
            other => candle_core::bail!(
                "bilinear sampler: a {other:?} map for a sampler of {} x {} cells",
                self.src_h,
                self.src_w
            ),
        }
        if self.fused(map) {
            return map.contiguous()?.apply_op1(Gather {
                corners: self.corners.clone(),
                planes: false,
            });
        }
        self.sample_flat_reference(map)
    }

    /// Whether the fused op takes `map` (f32 on the fast kernels).
    fn fused(&self, map: &Tensor) -> bool {
        kernels() == Kernels::Fast && map.dtype() == candle_core::DType::F32
    }

    /// [`Self::sample_flat`] as four `index_select`s, weights and sums.
    fn sample_flat_reference(&self, map: &Tensor) -> Result<Tensor> {
        let mut out: Option<Tensor> = None;
        for k in 0..4 {
            let term = map.index_select(&self.idx[k], 0)?.broadcast_mul(&self.weights[k])?;
            out = Some(match out {
                None => term,
                Some(o) => (o + term)?,
            });
        }
        Ok(out.expect("four corners"))
    }

    /// Samples an NCHW map [B, C, H, W] -> [B, C, N].
    pub fn sample_nchw(&self, map: &Tensor) -> Result<Tensor> {
        let (b, c, h, w) = map.dims4()?;
        if (h, w) != (self.src_h, self.src_w) {
            candle_core::bail!(
                "bilinear sampler: a {h} x {w} map for a sampler of {} x {}",
                self.src_h,
                self.src_w
            );
        }
        if self.fused(map) {
            return map.contiguous()?.reshape((b, c, h * w))?.apply_op1(Gather {
                corners: self.corners.clone(),
                planes: true,
            });
        }
        self.sample_nchw_reference(map)
    }

    /// [`Self::sample_nchw`] through channels-last [`Self::sample_flat_reference`].
    fn sample_nchw_reference(&self, map: &Tensor) -> Result<Tensor> {
        let (b, c, h, w) = map.dims4()?;
        let flat = map.permute((0, 2, 3, 1))?.reshape((b * h * w, c))?;
        let per: Vec<Tensor> = (0..b)
            .map(|i| self.sample_flat_reference(&flat.narrow(0, i * h * w, h * w)?))
            .collect::<Result<_>>()?;
        Tensor::stack(&per, 0)?.permute((0, 2, 1))?.contiguous()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Var;

    use crate::test_support::max_abs_diff as max_diff;

    #[test]
    fn the_fused_op_equals_the_index_select_path_forward_and_gradients() {
        let dev = Device::Cpu;
        let (h, w) = (7, 11);
        // Positions inside, on the edges and outside the map, both borders.
        let pos: Vec<[f64; 2]> = (0..60)
            .map(|i| [(i as f64 * 0.37) % 13.0 - 1.0, (i as f64 * 0.61) % 9.0 - 1.0])
            .collect();
        for border in [Border::Zeros, Border::Clamp] {
            let s = BilinearSampler::new(h, w, &pos, border, &dev).unwrap();
            let planes = Var::from_tensor(&Tensor::randn(0f32, 1.0, (2, 3, h, w), &dev).unwrap()).unwrap();
            let fused = s.sample_nchw(planes.as_tensor()).unwrap();
            let reference = s.sample_nchw_reference(planes.as_tensor()).unwrap();
            assert_eq!(fused.dims(), &[2, 3, 60]);
            assert!(max_diff(&fused, &reference) < 1e-5);
            let g = Tensor::randn(0f32, 1.0, fused.dims(), &dev).unwrap();
            let gf = (fused * &g).unwrap().sum_all().unwrap().backward().unwrap();
            let gr = (reference * &g).unwrap().sum_all().unwrap().backward().unwrap();
            assert!(max_diff(gf.get(&planes).unwrap(), gr.get(&planes).unwrap()) < 1e-5);

            let flat = Var::from_tensor(&Tensor::randn(0f32, 1.0, (h * w, 5), &dev).unwrap()).unwrap();
            let fused = s.sample_flat(flat.as_tensor()).unwrap();
            let reference = s.sample_flat_reference(flat.as_tensor()).unwrap();
            assert!(max_diff(&fused, &reference) < 1e-5);
            let g = Tensor::randn(0f32, 1.0, fused.dims(), &dev).unwrap();
            let gf = (fused * &g).unwrap().sum_all().unwrap().backward().unwrap();
            let gr = (reference * &g).unwrap().sum_all().unwrap().backward().unwrap();
            assert!(max_diff(gf.get(&flat).unwrap(), gr.get(&flat).unwrap()) < 1e-5);
        }
        // Enough positions that the flat path splits them over several tasks.
        let many: Vec<[f64; 2]> = (0..7001)
            .map(|i| [(i as f64 * 0.037) % 13.0 - 1.0, (i as f64 * 0.061) % 9.0 - 1.0])
            .collect();
        let s = BilinearSampler::new(h, w, &many, Border::Zeros, &dev).unwrap();
        let flat = Tensor::randn(0f32, 1.0, (h * w, 5), &dev).unwrap();
        let fused = s.sample_flat(&flat).unwrap();
        assert_eq!(fused.dims(), &[7001, 5]);
        assert!(max_diff(&fused, &s.sample_flat_reference(&flat).unwrap()) < 1e-5);
        // A map of the wrong size is an error naming the sampler, not a wrong read.
        let s = BilinearSampler::new(h, w, &pos, Border::Zeros, &dev).unwrap();
        let wrong = Tensor::zeros((1, 1, h, w + 1), candle_core::DType::F32, &dev).unwrap();
        assert!(
            s.sample_nchw(&wrong)
                .unwrap_err()
                .to_string()
                .contains("bilinear sampler")
        );
    }

    #[test]
    fn matches_hand_values_and_handles_borders() {
        let dev = Device::Cpu;
        // 2x3 map, one channel: rows [0 1 2], [10 11 12].
        let map = Tensor::new(&[[0f32], [1.0], [2.0], [10.0], [11.0], [12.0]], &dev).unwrap();
        let pos = [
            [0.5, 0.5],
            [1.0, 0.0],
            [2.0, 1.0],
            [0.25, 0.75],
            [3.5, 0.0],
            [-1.0, -1.0],
        ];
        let s = BilinearSampler::new(2, 3, &pos, Border::Zeros, &dev).unwrap();
        let v: Vec<f32> = s.sample_flat(&map).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let want = [5.5, 1.0, 12.0, 0.25 + 7.5, 0.0, 0.0];
        for (a, b) in v.iter().zip(want) {
            assert!((a - b).abs() < 1e-5, "{v:?}");
        }
        let c = BilinearSampler::new(2, 3, &[[3.5, 0.0], [-1.0, 5.0]], Border::Clamp, &dev).unwrap();
        let v: Vec<f32> = c.sample_flat(&map).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(v, vec![2.0, 10.0]);
    }

    #[test]
    fn feature_gradients_match_finite_differences() {
        let dev = Device::Cpu;
        let vals: Vec<f64> = (0..12).map(|i| ((i * 7 % 5) as f64) * 0.3 - 0.4).collect();
        let pos = [[0.3, 0.6], [1.7, 0.2], [2.5, 1.9], [0.0, 2.4]];
        let s = BilinearSampler::new(3, 4, &pos, Border::Zeros, &dev).unwrap();
        // Loss = sum of squares of the samples, in f32.
        let loss_of = |v: &[f64]| -> f64 {
            let t = Tensor::from_vec(v.iter().map(|&x| x as f32).collect::<Vec<_>>(), (12, 1), &dev).unwrap();
            s.sample_flat(&t)
                .unwrap()
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap() as f64
        };
        let var = Var::from_tensor(
            &Tensor::from_vec(vals.iter().map(|&x| x as f32).collect::<Vec<_>>(), (12, 1), &dev).unwrap(),
        )
        .unwrap();
        let loss = s
            .sample_flat(var.as_tensor())
            .unwrap()
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap();
        let g: Vec<f32> = loss
            .backward()
            .unwrap()
            .get(&var)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        for i in 0..12 {
            let eps = 1e-2;
            let mut p = vals.clone();
            p[i] += eps;
            let mut m = vals.clone();
            m[i] -= eps;
            let fd = (loss_of(&p) - loss_of(&m)) / (2.0 * eps);
            assert!(
                (fd - g[i] as f64).abs() < 2e-3,
                "element {i}: analytic {} vs numeric {fd}",
                g[i]
            );
        }
    }
}
