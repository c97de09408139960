//! BEV warping between agent frames: features computed in agent A's BEV are
//! resampled onto agent B's grid from the relative pose, the step every
//! intermediate-fusion architecture needs before combining agents.

use crate::config::GridSpec;
use crate::sampler::{BilinearSampler, Border};
use candle_core::{Device, Result, Tensor};
use nalgebra::{Isometry3, Point3};

/// A BEV grid at some resolution: extents and cell size (the pillar grid
/// at a backbone stride).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BevGeometry {
    pub x_min: f64,
    pub y_min: f64,
    pub cell_m: f64,
    pub width: usize,
    pub height: usize,
}

impl BevGeometry {
    /// The grid of `spec` downsampled by `stride`.
    pub fn of(spec: &GridSpec, stride: usize) -> BevGeometry {
        BevGeometry {
            x_min: spec.x_min,
            y_min: spec.y_min,
            cell_m: spec.cell_m * stride as f64,
            width: spec.width() / stride,
            height: spec.height() / stride,
        }
    }

    /// Centre of cell (row, column) in metres.
    pub fn centre(&self, r: usize, c: usize) -> [f64; 2] {
        [
            self.x_min + (c as f64 + 0.5) * self.cell_m,
            self.y_min + (r as f64 + 0.5) * self.cell_m,
        ]
    }

    /// Continuous (column, row) pixel coordinate of a point (cell centres at integers).
    pub fn pixel(&self, x: f64, y: f64) -> [f64; 2] {
        [
            (x - self.x_min) / self.cell_m - 0.5,
            (y - self.y_min) / self.cell_m - 0.5,
        ]
    }
}

/// The sampler that brings a map on `geom` in the source agent's frame onto
/// the same grid in the target agent's frame. `source_from_target` maps
/// target-frame coordinates to source-frame ones. Cells whose source position
/// falls off the source map get zero.
pub fn warp_sampler(geom: &BevGeometry, source_from_target: &Isometry3<f64>, dev: &Device) -> Result<BilinearSampler> {
    let mut pos = Vec::with_capacity(geom.width * geom.height);
    for r in 0..geom.height {
        for c in 0..geom.width {
            let [x, y] = geom.centre(r, c);
            let p = source_from_target * Point3::new(x, y, 0.0);
            pos.push(geom.pixel(p.x, p.y));
        }
    }
    BilinearSampler::new(geom.height, geom.width, &pos, Border::Zeros, dev)
}

/// Warps an NCHW map with a sampler from [`warp_sampler`].
pub fn warp(map: &Tensor, sampler: &BilinearSampler) -> Result<Tensor> {
    let (b, c, h, w) = map.dims4()?;
    sampler.sample_nchw(map)?.reshape((b, c, h, w))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ModelConfig;
    use sim::frames::ground_pose;

    fn one_hot(geom: &BevGeometry, r: usize, c: usize) -> Tensor {
        let mut v = vec![0f32; geom.width * geom.height];
        v[r * geom.width + c] = 1.0;
        Tensor::from_vec(v, (1, 1, geom.height, geom.width), &Device::Cpu).unwrap()
    }

    fn argmax(t: &Tensor, geom: &BevGeometry) -> (usize, usize, f32) {
        let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        let (i, m) = v
            .iter()
            .enumerate()
            .fold((0, f32::MIN), |a, (i, &x)| if x > a.1 { (i, x) } else { a });
        (i / geom.width, i % geom.width, m)
    }

    #[test]
    fn identity_warp_is_identity() {
        let geom = BevGeometry::of(&ModelConfig::cpu().grid, 1);
        let x = Tensor::randn(0f32, 1.0, (1, 3, geom.height, geom.width), &Device::Cpu).unwrap();
        let s = warp_sampler(&geom, &Isometry3::identity(), &Device::Cpu).unwrap();
        let y = warp(&x, &s).unwrap();
        let d = crate::test_support::max_abs_diff(&y, &x);
        assert!(d < 1e-6);
    }

    #[test]
    fn a_known_translation_moves_a_one_hot_by_the_right_cells() {
        let geom = BevGeometry::of(&ModelConfig::cpu().grid, 1);
        // The source agent stands 1.6 m ahead and 2.4 m left of the target:
        // target = source + (1.6, 2.4), i.e. +2 columns and +3 rows.
        let target_from_source = ground_pose(1.6, 2.4, 0.0);
        let s = warp_sampler(&geom, &target_from_source.inverse(), &Device::Cpu).unwrap();
        let y = warp(&one_hot(&geom, 20, 50), &s).unwrap();
        assert_eq!(argmax(&y, &geom), (23, 52, 1.0));
        // A 90-degree turn: source (x, y) -> target (-y, x). The cell at
        // source (+4 m, 0) lands at target (0, +4 m).
        let turn = ground_pose(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        let s = warp_sampler(&geom, &turn.inverse(), &Device::Cpu).unwrap();
        let [u, v] = geom.pixel(4.0 + 0.4, 0.4);
        let y = warp(&one_hot(&geom, v.round() as usize, u.round() as usize), &s).unwrap();
        let [tu, tv] = geom.pixel(-0.4, 4.4);
        let (r, c, m) = argmax(&y, &geom);
        assert_eq!((r, c), (tv.round() as usize, tu.round() as usize));
        assert!((m - 1.0).abs() < 1e-5);
    }
}
