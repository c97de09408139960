//! A differentiable bilinear sampler with precomputed corner indices and
//! weights (candle has no `grid_sample`). When the sampling positions are
//! fixed by geometry (a pose warp, a polar sector) the indices and weights
//! are computed once and reused every forward pass; gradients flow to the
//! features through `index_select` (whose backward is `index_add`).

use candle_core::{Device, Result, Tensor};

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
    pub positions: usize,
    pub src_h: usize,
    pub src_w: usize,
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
        Ok(BilinearSampler {
            idx: [mk_i(&idx[0])?, mk_i(&idx[1])?, mk_i(&idx[2])?, mk_i(&idx[3])?],
            weights: [mk_w(&wts[0])?, mk_w(&wts[1])?, mk_w(&wts[2])?, mk_w(&wts[3])?],
            positions: n,
            src_h,
            src_w,
        })
    }

    /// Samples a channels-last flattened map [H*W, C] -> [N, C].
    pub fn sample_flat(&self, map: &Tensor) -> Result<Tensor> {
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
        let flat = map.permute((0, 2, 3, 1))?.reshape((b * h * w, c))?;
        let per: Vec<Tensor> = (0..b)
            .map(|i| self.sample_flat(&flat.narrow(0, i * h * w, h * w)?))
            .collect::<Result<_>>()?;
        Tensor::stack(&per, 0)?.permute((0, 2, 1))?.contiguous()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Var;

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
