//! RG-Attn (paper section 3, eqs. 1a-1d): cross-modal fusion of a camera's
//! features into a LiDAR BEV by attention restricted to the camera's view.
//!
//! Geometry: the camera's BEV position t and heading in the target agent's
//! frame j come from T_{i->j} and the camera extrinsics; the FOV is split
//! into W2 columns (the columns of F_cam) and each column into h radial bins
//! up to R = half the BEV diagonal. GridSectorSample samples F_bev on that
//! polar grid (F_sub [C1, h, W2]); per column, the h radial tokens attend to
//! the H2 camera row tokens (multi-head, the W2 columns are the batch);
//! GridSectorInverse samples the fused polar map back at every BEV cell
//! inside the sector (zero outside) and the result is added to F_bev.
//!
//! Column angles follow the pinhole model exactly: F_cam column c sits at
//! the image coordinate u_c its [`ColumnPlacement`] gives (the centre of
//! the encoder's receptive field; older files: c (W - 1) / (W2 - 1)), i.e.
//! at bearing yaw + atan((cx - u_c) / fx), column 0 on the left
//! (counter-clockwise) edge. Spans are handled relative to the camera
//! heading, so sectors crossing +/-pi need no special case. The sector apex
//! is the camera position, as the paper says (the authors' code uses the
//! LiDAR origin).

use crate::camera::ColumnPlacement;
use crate::sampler::{BilinearSampler, Border};
use crate::warp::BevGeometry;
use candle_core::{D, Device, Module, Result, Tensor};
use candle_nn::{Linear, VarBuilder};
use nalgebra::{Isometry3, Point3, Vector3};
use rand::{Rng, SeedableRng};
use std::f64::consts::PI;

/// A camera as RG-Attn needs it: pose in the target BEV frame and intrinsics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SectorCamera {
    /// Optical frame -> target agent frame (T_{i->j} * optical_to_agent_i).
    pub optical_to_target: Isometry3<f64>,
    pub width: f64,
    pub fx: f64,
    pub cx: f64,
    /// Where the W2 columns of F_cam sit in the image.
    pub columns: ColumnPlacement,
}

/// Set_{ik->j}: apex, heading, the W2 column bearings and h radii.
#[derive(Debug, Clone, PartialEq)]
pub struct SectorGeometry {
    /// Camera position on the ground plane of the target frame.
    pub apex: [f64; 2],
    /// Bearing of the optical axis in the target frame.
    pub yaw: f64,
    /// Column bearings relative to `yaw` (column 0 leftmost = largest).
    pub rel_bearings: Vec<f64>,
    pub radii: Vec<f64>,
    pub max_radius: f64,
    cam: SectorCamera,
    w2: usize,
}

impl SectorGeometry {
    pub fn new(cam: &SectorCamera, w2: usize, h: usize, max_radius: f64) -> SectorGeometry {
        let t = cam.optical_to_target.translation.vector;
        let axis = cam.optical_to_target.rotation * Vector3::z();
        let yaw = axis.y.atan2(axis.x);
        let rel_bearings = (0..w2)
            .map(|c| {
                let u = cam.columns.u(c as f64);
                ((cam.cx - u) / cam.fx).atan()
            })
            .collect();
        let radii = (0..h).map(|i| (i as f64 + 0.5) * max_radius / h as f64).collect();
        SectorGeometry {
            apex: [t.x, t.y],
            yaw,
            rel_bearings,
            radii,
            max_radius,
            cam: *cam,
            w2,
        }
    }

    /// The FOV span as absolute bearings [theta_start, theta_end] (start on
    /// the right edge; may exceed pi, i.e. cross the +/-pi cut).
    pub fn span(&self) -> [f64; 2] {
        let half_l = ((self.cam.cx) / self.cam.fx).atan();
        let half_r = ((self.cam.width - 1.0 - self.cam.cx) / self.cam.fx).atan();
        [self.yaw - half_r, self.yaw + half_l]
    }

    /// Ground-plane point of (radial bin i, column c).
    pub fn point(&self, i: usize, c: usize) -> [f64; 2] {
        let th = self.yaw + self.rel_bearings[c];
        [
            self.apex[0] + self.radii[i] * th.cos(),
            self.apex[1] + self.radii[i] * th.sin(),
        ]
    }

    /// Continuous (column, radial bin) coordinate of a ground-plane point, if
    /// it lies inside the sector.
    pub fn polar_coord(&self, x: f64, y: f64) -> Option<[f64; 2]> {
        let (dx, dy) = (x - self.apex[0], y - self.apex[1]);
        let r = dx.hypot(dy);
        if r > self.max_radius {
            return None;
        }
        // Bearing relative to the optical axis, in (-pi, pi].
        let mut rel = dy.atan2(dx) - self.yaw;
        rel -= (2.0 * PI) * ((rel + PI) / (2.0 * PI)).floor();
        let (first, last) = (self.rel_bearings[0], *self.rel_bearings.last().expect("w2 >= 1"));
        if rel > first || rel < last {
            return None;
        }
        let u = self.cam.cx - self.cam.fx * rel.tan();
        let col = self.cam.columns.column(u);
        let bin = r * self.radii.len() as f64 / self.max_radius - 0.5;
        Some([col, bin.max(0.0)])
    }

    /// GridSectorSample: samples a map on `geom` at the polar grid, positions
    /// in (radial bin, column) order; samples off the map read zero.
    pub fn forward_sampler(&self, geom: &BevGeometry, dev: &Device) -> Result<BilinearSampler> {
        let mut pos = Vec::with_capacity(self.radii.len() * self.w2);
        for i in 0..self.radii.len() {
            for c in 0..self.w2 {
                let [x, y] = self.point(i, c);
                pos.push(geom.pixel(x, y));
            }
        }
        BilinearSampler::new(geom.height, geom.width, &pos, Border::Zeros, dev)
    }

    /// GridSectorInverse: for every BEV cell of `geom`, samples the polar map
    /// [h, W2] at the cell's (column, radius); returns the sampler and the
    /// [H*W, 1] mask of cells inside the sector.
    pub fn inverse_sampler(&self, geom: &BevGeometry, dev: &Device) -> Result<(BilinearSampler, Tensor)> {
        let mut pos = Vec::with_capacity(geom.width * geom.height);
        let mut mask = Vec::with_capacity(geom.width * geom.height);
        for r in 0..geom.height {
            for c in 0..geom.width {
                let [x, y] = geom.centre(r, c);
                match self.polar_coord(x, y) {
                    Some(p) => {
                        pos.push(p);
                        mask.push(1f32);
                    }
                    None => {
                        pos.push([0.0, 0.0]);
                        mask.push(0.0);
                    }
                }
            }
        }
        let s = BilinearSampler::new(self.radii.len(), self.w2, &pos, Border::Clamp, dev)?;
        Ok((s, Tensor::from_vec(mask, (geom.width * geom.height, 1), dev)?))
    }
}

/// Set_{ik->j} resolved against one BEV grid: the GridSectorSample and
/// GridSectorInverse samplers and the sector mask, built once per geometry
/// and reused by every forward pass.
#[derive(Debug, Clone)]
pub struct SectorSamplers {
    pub geometry: SectorGeometry,
    forward: BilinearSampler,
    inverse: BilinearSampler,
    /// [H*W, 1]: 1 for BEV cells inside the sector.
    mask: Tensor,
}

impl SectorSamplers {
    pub fn new(geometry: SectorGeometry, bev: &BevGeometry, dev: &Device) -> Result<SectorSamplers> {
        let forward = geometry.forward_sampler(bev, dev)?;
        let (inverse, mask) = geometry.inverse_sampler(bev, dev)?;
        Ok(SectorSamplers {
            geometry,
            forward,
            inverse,
            mask,
        })
    }
}

/// The sector samplers of recent geometries, most recently used first: a
/// camera painting its own agent's map (ptp, prgaf, single_lc) has the same
/// geometry on every frame, so its samplers are built once and reused. A
/// clone starts empty.
#[derive(Debug, Default)]
pub struct SamplerCache {
    entries: std::sync::Mutex<Vec<(SectorGeometry, BevGeometry, std::sync::Arc<SectorSamplers>)>>,
}

/// Geometries a [`SamplerCache`] keeps (a few cameras per agent, a few levels).
const SAMPLER_CACHE_ENTRIES: usize = 16;

impl Clone for SamplerCache {
    fn clone(&self) -> SamplerCache {
        SamplerCache::default()
    }
}

impl SamplerCache {
    /// The samplers of `geometry` on `bev`, built on first use.
    pub fn get(
        &self,
        geometry: SectorGeometry,
        bev: &BevGeometry,
        dev: &Device,
    ) -> Result<std::sync::Arc<SectorSamplers>> {
        let mut entries = self.entries.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        if let Some(i) = entries.iter().position(|(g, b, _)| g == &geometry && b == bev) {
            let hit = entries.remove(i);
            let samplers = hit.2.clone();
            entries.insert(0, hit);
            return Ok(samplers);
        }
        let samplers = std::sync::Arc::new(SectorSamplers::new(geometry.clone(), bev, dev)?);
        entries.insert(0, (geometry, *bev, samplers.clone()));
        entries.truncate(SAMPLER_CACHE_ENTRIES);
        Ok(samplers)
    }

    /// Geometries held.
    pub fn len(&self) -> usize {
        self.entries.lock().map_or(0, |e| e.len())
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Camera position of a sector's apex, for callers holding an agent pose chain.
pub fn optical_to_target(target_from_agent: &Isometry3<f64>, optical_to_agent: &Isometry3<f64>) -> Isometry3<f64> {
    target_from_agent * optical_to_agent
}

/// A source of dropout masks (keep-scaled, the given shape) for training.
pub type DropoutMask = dyn FnMut(&[usize]) -> Result<Tensor>;

/// How tokens are told where they are.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PositionalEncoding {
    None,
    /// One learnable tensor for the h BEV radial tokens, one for the H2 camera rows.
    Learnable,
    /// Depth-height hybrid: sinusoids of each radial bin's depth (BEV tokens)
    /// and each camera row's height in the image (camera tokens), projected
    /// by learnable linear maps.
    DepthHeight,
}

impl PositionalEncoding {
    pub const ALL: [PositionalEncoding; 3] = [
        PositionalEncoding::None,
        PositionalEncoding::Learnable,
        PositionalEncoding::DepthHeight,
    ];

    pub fn name(self) -> &'static str {
        match self {
            PositionalEncoding::None => "none",
            PositionalEncoding::Learnable => "learnable",
            PositionalEncoding::DepthHeight => "depth_height",
        }
    }

    pub fn parse(name: &str) -> Option<PositionalEncoding> {
        Self::ALL.into_iter().find(|p| p.name() == name)
    }
}

/// Sinusoidal features of values in [0, 1]: [n, 2 * freqs].
fn sinusoids(values: &[f64], freqs: usize, dev: &Device) -> Result<Tensor> {
    let mut v = Vec::with_capacity(values.len() * 2 * freqs);
    for &x in values {
        for k in 0..freqs {
            let w = PI * (1u64 << k) as f64;
            v.push((w * x).sin() as f32);
            v.push((w * x).cos() as f32);
        }
    }
    Tensor::from_vec(v, (values.len(), 2 * freqs), dev)
}

/// The learned part of RG-Attn: positional encoding, projections and
/// column-wise multi-head attention.
#[derive(Debug, Clone)]
pub struct RgAttn {
    pub c1: usize,
    pub c2: usize,
    pub h: usize,
    pub h2: usize,
    pub heads: usize,
    pub dropout: f64,
    pe: PositionalEncoding,
    pe_bev: Option<Tensor>,
    pe_cam: Option<Tensor>,
    q: Linear,
    k: Linear,
    v: Linear,
    out: Linear,
}

const PE_FREQS: usize = 6;

impl RgAttn {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        c1: usize,
        c2: usize,
        h: usize,
        h2: usize,
        heads: usize,
        pe: PositionalEncoding,
        vb: VarBuilder,
    ) -> Result<RgAttn> {
        if !c1.is_multiple_of(heads) {
            candle_core::bail!("RG-Attn: C1 = {c1} is not divisible by {heads} heads");
        }
        let (pe_bev, pe_cam) = match pe {
            PositionalEncoding::None => (None, None),
            PositionalEncoding::Learnable => (
                Some(vb.get_with_hints((h, c1), "pe_bev", candle_nn::Init::Randn { mean: 0.0, stdev: 0.02 })?),
                Some(vb.get_with_hints((h2, c2), "pe_cam", candle_nn::Init::Randn { mean: 0.0, stdev: 0.02 })?),
            ),
            PositionalEncoding::DepthHeight => (
                Some(vb.get_with_hints(
                    (c1, 2 * PE_FREQS),
                    "pe_depth.weight",
                    candle_nn::Init::Randn { mean: 0.0, stdev: 0.02 },
                )?),
                Some(vb.get_with_hints(
                    (c2, 2 * PE_FREQS),
                    "pe_height.weight",
                    candle_nn::Init::Randn { mean: 0.0, stdev: 0.02 },
                )?),
            ),
        };
        Ok(RgAttn {
            c1,
            c2,
            h,
            h2,
            heads,
            dropout: 0.1,
            pe,
            pe_bev,
            pe_cam,
            q: candle_nn::linear(c1, c1, vb.pp("q"))?,
            k: candle_nn::linear(c2, c1, vb.pp("k"))?,
            v: candle_nn::linear(c2, c1, vb.pp("v"))?,
            out: candle_nn::linear(c1, c1, vb.pp("out"))?,
        })
    }

    /// Positional terms added to BEV tokens [h, C1] and camera tokens [H2, C2].
    fn positional(&self, geom: &SectorGeometry, dev: &Device) -> Result<(Option<Tensor>, Option<Tensor>)> {
        match self.pe {
            PositionalEncoding::None => Ok((None, None)),
            PositionalEncoding::Learnable => Ok((self.pe_bev.clone(), self.pe_cam.clone())),
            PositionalEncoding::DepthHeight => {
                let depth: Vec<f64> = geom.radii.iter().map(|r| r / geom.max_radius).collect();
                let rows: Vec<f64> = (0..self.h2).map(|v| (v as f64 + 0.5) / self.h2 as f64).collect();
                let wd = self.pe_bev.as_ref().expect("set for DepthHeight");
                let wh = self.pe_cam.as_ref().expect("set for DepthHeight");
                Ok((
                    Some(sinusoids(&depth, PE_FREQS, dev)?.matmul(&wd.t()?)?),
                    Some(sinusoids(&rows, PE_FREQS, dev)?.matmul(&wh.t()?)?),
                ))
            }
        }
    }

    /// Fuses one camera into F_bev [B, C1, H1, W1] (on the grid `sector` was
    /// built for) with F_cam [B, C2, H2, W2]:
    /// returns the residual term (zero outside the sector). `drop` is a
    /// seeded source of dropout masks during training (None: no dropout).
    pub fn fuse(
        &self,
        fbev: &Tensor,
        fcam: &Tensor,
        sector: &SectorSamplers,
        drop: Option<&mut DropoutMask>,
    ) -> Result<Tensor> {
        let dev = fbev.device();
        let geom = &sector.geometry;
        let (b, c1, hh, ww) = fbev.dims4()?;
        let (_, c2, h2, w2) = fcam.dims4()?;
        let h = self.h;
        // GridSectorSample -> tokens [B * W2, h, C1].
        let fsub = sector.forward.sample_nchw(fbev)?; // [B, C1, h * W2]
        let bev_tok = fsub
            .reshape((b, c1, h, w2))?
            .permute((0, 3, 2, 1))?
            .contiguous()?
            .reshape((b * w2, h, c1))?;
        let cam_tok = fcam.permute((0, 3, 2, 1))?.contiguous()?.reshape((b * w2, h2, c2))?;
        let (pb, pc) = self.positional(geom, dev)?;
        let bev_tok = match &pb {
            Some(p) => bev_tok.broadcast_add(p)?,
            None => bev_tok,
        };
        let cam_tok = match &pc {
            Some(p) => cam_tok.broadcast_add(p)?,
            None => cam_tok,
        };
        let dh = c1 / self.heads;
        let split = |t: Tensor, n: usize| -> Result<Tensor> {
            t.reshape((b * w2, n, self.heads, dh))?.transpose(1, 2)?.contiguous()
        };
        let q = split(self.q.forward(&bev_tok)?, h)?;
        let k = split(self.k.forward(&cam_tok)?, h2)?;
        let v = split(self.v.forward(&cam_tok)?, h2)?;
        let scores = (q.matmul(&k.transpose(2, 3)?.contiguous()?)? / (dh as f64).sqrt())?;
        // The generic softmax: softmax_last_dim has no gradient in candle 0.11.
        let mut attn = candle_nn::ops::softmax(&scores, D::Minus1)?;
        if let Some(mask_of) = drop {
            let keep = mask_of(attn.dims())?;
            attn = (attn * keep)?;
        }
        let fused = attn
            .matmul(&v)?
            .transpose(1, 2)?
            .contiguous()?
            .reshape((b * w2, h, c1))?;
        let fused = self.out.forward(&fused)?; // [B * W2, h, C1]
        // Polar map channels-last [h * W2, C1] per sample, then GridSectorInverse.
        let polar = fused
            .reshape((b, w2, h, c1))?
            .permute((0, 2, 1, 3))?
            .contiguous()?
            .reshape((b, h * w2, c1))?;
        let per: Vec<Tensor> = (0..b)
            .map(|i| sector.inverse.sample_flat(&polar.get(i)?)?.broadcast_mul(&sector.mask))
            .collect::<Result<_>>()?;
        Tensor::stack(&per, 0)?
            .reshape((b, hh, ww, c1))?
            .permute((0, 3, 1, 2))?
            .contiguous()
    }
}

/// A dropout mask source from a seeded RNG: keep with probability 1 - p, scaled by 1 / (1 - p).
pub fn seeded_dropout(p: f64, seed: u64, dev: &Device) -> impl FnMut(&[usize]) -> Result<Tensor> + use<> {
    let mut local = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let dev = dev.clone();
    move |dims: &[usize]| {
        let n: usize = dims.iter().product();
        let scale = (1.0 / (1.0 - p)) as f32;
        let v: Vec<f32> = (0..n)
            .map(|_| if local.random_bool(1.0 - p) { scale } else { 0.0 })
            .collect();
        Tensor::from_vec(v, dims, &dev)
    }
}

/// Ground-plane position of a camera given its pose in the target frame.
pub fn camera_ground_position(optical_to_target: &Isometry3<f64>) -> [f64; 2] {
    let p = optical_to_target * Point3::origin();
    [p.x, p.y]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ModelConfig;
    use nalgebra::{Matrix3, Translation3, UnitQuaternion};

    /// A level camera at (x, y) looking along bearing `yaw`, 90 deg FOV, 320 px wide.
    fn camera(x: f64, y: f64, yaw: f64) -> SectorCamera {
        // Optical axes in a body looking along +x: z = +x, x = -y, y = -z.
        let body = Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
        let rot = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw) * UnitQuaternion::from_matrix(&body);
        SectorCamera {
            optical_to_target: Isometry3::from_parts(Translation3::new(x, y, 1.6), rot),
            width: 320.0,
            fx: 160.0,
            cx: 159.5,
            columns: ColumnPlacement::receptive_field(&ModelConfig::cpu().camera, 320.0, 64),
        }
    }

    fn geom() -> BevGeometry {
        BevGeometry::of(&ModelConfig::cpu().grid, 1)
    }

    fn one_hot_at(g: &BevGeometry, x: f64, y: f64) -> (Tensor, usize, usize) {
        let [u, v] = g.pixel(x, y);
        let (r, c) = (v.round() as usize, u.round() as usize);
        let mut d = vec![0f32; g.width * g.height];
        d[r * g.width + c] = 1.0;
        (
            Tensor::from_vec(d, (1, 1, g.height, g.width), &Device::Cpu).unwrap(),
            r,
            c,
        )
    }

    /// The (radial bin, column) of F_sub's largest entry and that value.
    fn argmax_sub(s: &SectorGeometry, t: &Tensor, w2: usize) -> (usize, usize, f32) {
        let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        let (i, m) = v
            .iter()
            .enumerate()
            .fold((0, 0f32), |a, (i, &x)| if x > a.1 { (i, x) } else { a });
        let _ = s;
        (i / w2, i % w2, m)
    }

    #[test]
    fn the_sampler_cache_builds_each_geometry_once() {
        let dev = Device::Cpu;
        let g = BevGeometry {
            x_min: -10.0,
            y_min: -10.0,
            cell_m: 1.0,
            width: 20,
            height: 20,
        };
        let cache = SamplerCache::default();
        let a = cache
            .get(SectorGeometry::new(&camera(0.0, 0.0, 0.0), 10, 16, 14.3), &g, &dev)
            .unwrap();
        let b = cache
            .get(SectorGeometry::new(&camera(0.0, 0.0, 0.0), 10, 16, 14.3), &g, &dev)
            .unwrap();
        assert!(std::sync::Arc::ptr_eq(&a, &b), "the same geometry is built once");
        let c = cache
            .get(SectorGeometry::new(&camera(1.0, 0.0, 0.0), 10, 16, 14.3), &g, &dev)
            .unwrap();
        assert!(!std::sync::Arc::ptr_eq(&a, &c), "another pose is another geometry");
        assert_eq!(cache.len(), 2);
        for k in 0..20 {
            cache
                .get(SectorGeometry::new(&camera(k as f64, 1.0, 0.0), 10, 16, 14.3), &g, &dev)
                .unwrap();
        }
        assert_eq!(cache.len(), SAMPLER_CACHE_ENTRIES, "bounded");
        assert!(cache.clone().is_empty());
    }

    #[test]
    fn a_one_hot_feature_lands_in_the_expected_column_and_bin_for_every_yaw_and_agent() {
        let g = geom();
        let (w2, h) = (64, 64);
        let rmax = ModelConfig::cpu().grid.half_diagonal();
        // (camera x, y, yaw; feature range and bearing relative to the optical axis)
        for (cx, cy, yaw) in [
            (0.0, 0.0, 0.0),
            (0.0, 0.0, PI / 2.0),
            (0.0, 0.0, PI),
            (-10.0, 6.0, -2.5),
        ] {
            for (range, rel) in [(12.0, 0.0), (20.0, 0.5), (8.0, -0.7)] {
                let s = SectorGeometry::new(&camera(cx, cy, yaw), w2, h, rmax);
                let th = yaw + rel;
                let (x, y) = (cx + range * th.cos(), cy + range * th.sin());
                if !ModelConfig::cpu().grid.contains(x, y) {
                    continue;
                }
                let (t, r, c) = one_hot_at(&g, x, y);
                // The cell centre actually holding the feature:
                let [px, py] = g.centre(r, c);
                let [col, bin] = s.polar_coord(px, py).expect("inside the FOV");
                let sub = s.forward_sampler(&g, &Device::Cpu).unwrap().sample_nchw(&t).unwrap();
                let (bi, ci, m) = argmax_sub(&s, &sub, w2);
                assert!(m > 0.2, "yaw {yaw} rel {rel}: feature not sampled ({m})");
                assert!(
                    (ci as f64 - col).abs() <= 1.5 && (bi as f64 - bin).abs() <= 1.5,
                    "yaw {yaw} rel {rel}: at ({bi},{ci}), expected ({bin:.1},{col:.1})"
                );
                // Hand check of the expected column: bearing rel -> u = cx - fx tan(rel).
                let u = 159.5 - 160.0 * ((py - cy).atan2(px - cx) - yaw).tan();
                // and u -> column: F_cam column c sits at u = 0.5 + c * 8 * 39 / 63.
                assert!((col - (u - 0.5) / (8.0 * 39.0 / 63.0)).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn a_feature_behind_the_camera_appears_in_no_column() {
        let g = geom();
        let s = SectorGeometry::new(&camera(0.0, 0.0, 0.0), 64, 64, 57.0);
        let (t, _, _) = one_hot_at(&g, -15.0, 1.0);
        let sub = s.forward_sampler(&g, &Device::Cpu).unwrap().sample_nchw(&t).unwrap();
        assert_eq!(sub.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap(), 0.0);
        assert!(s.polar_coord(-15.0, 1.0).is_none());
    }

    #[test]
    fn spans_crossing_pi_are_handled() {
        // Looking along -x: the FOV spans pi - 45deg .. pi + 45deg.
        let s = SectorGeometry::new(&camera(0.0, 0.0, PI), 64, 64, 57.0);
        let [a, b] = s.span();
        assert!(a < PI && b > PI, "{a} {b}");
        // Points just above and below the -x axis are both inside, on opposite halves.
        let up = s.polar_coord(-10.0, 1.0).unwrap();
        let down = s.polar_coord(-10.0, -1.0).unwrap();
        // Looking along -x, +y is on the camera's right: larger image column.
        assert!(up[0] > 31.5 && down[0] < 31.5, "{up:?} {down:?}");
    }

    #[test]
    fn sample_then_inverse_reproduces_a_smooth_field_inside_the_sector_and_zero_outside() {
        let g = geom();
        let s = SectorGeometry::new(&camera(0.0, 0.0, 0.3), 64, 64, ModelConfig::cpu().grid.half_diagonal());
        let mut v = Vec::with_capacity(g.width * g.height);
        for r in 0..g.height {
            for c in 0..g.width {
                let [x, y] = g.centre(r, c);
                v.push((0.05 * x).sin() as f32 + (0.07 * y).cos() as f32);
            }
        }
        let field = Tensor::from_vec(v.clone(), (1, 1, g.height, g.width), &Device::Cpu).unwrap();
        let sub = s
            .forward_sampler(&g, &Device::Cpu)
            .unwrap()
            .sample_nchw(&field)
            .unwrap(); // [1, 1, h*W2]
        let polar = sub.reshape((64 * 64, 1)).unwrap();
        let (inv, mask) = s.inverse_sampler(&g, &Device::Cpu).unwrap();
        let back: Vec<f32> = inv
            .sample_flat(&polar)
            .unwrap()
            .broadcast_mul(&mask)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let m: Vec<f32> = mask.flatten_all().unwrap().to_vec1().unwrap();
        let (mut worst, mut inside) = (0f32, 0);
        for i in 0..v.len() {
            if m[i] > 0.0 {
                let [x, y] = g.centre(i / g.width, i % g.width);
                // Away from the apex (polar cells there are smaller than BEV cells)
                // and from the map border (polar samples beyond it read zero).
                let grid = ModelConfig::cpu().grid;
                let interior =
                    x > grid.x_min + 2.0 && x < grid.x_max - 2.0 && y > grid.y_min + 2.0 && y < grid.y_max - 2.0;
                if x.hypot(y) > 8.0 && interior {
                    worst = worst.max((back[i] - v[i]).abs());
                    inside += 1;
                }
            } else {
                assert_eq!(back[i], 0.0);
            }
        }
        assert!(inside > 1000, "{inside} cells inside");
        assert!(worst < 0.08, "max error {worst} on a field of amplitude 2");
    }

    #[test]
    fn a_zeroed_camera_with_zero_biases_adds_nothing() {
        let dev = Device::Cpu;
        let vars = candle_nn::VarMap::new();
        let vb = VarBuilder::from_varmap(&vars, candle_core::DType::F32, &dev);
        let m = RgAttn::new(16, 4, 16, 6, 8, PositionalEncoding::Learnable, vb).unwrap();
        for (name, v) in vars.data().lock().unwrap().iter() {
            if name.ends_with("bias") {
                v.set(&v.as_tensor().zeros_like().unwrap()).unwrap();
            }
        }
        let g = BevGeometry {
            x_min: -12.8,
            y_min: -6.4,
            cell_m: 0.8,
            width: 32,
            height: 16,
        };
        let sector = SectorSamplers::new(SectorGeometry::new(&camera(0.0, 0.0, 0.0), 10, 16, 14.3), &g, &dev).unwrap();
        let fbev = Tensor::randn(0f32, 1.0, (1, 16, 16, 32), &dev).unwrap();
        // Learnable camera-row encodings would make zero features non-zero tokens: zero them too.
        let fcam = Tensor::zeros((1, 4, 6, 10), candle_core::DType::F32, &dev).unwrap();
        for (name, v) in vars.data().lock().unwrap().iter() {
            if name.ends_with("pe_cam") {
                v.set(&v.as_tensor().zeros_like().unwrap()).unwrap();
            }
        }
        let res = m.fuse(&fbev, &fcam, &sector, None).unwrap();
        let max = res.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert_eq!(max, 0.0, "V = 0 for zero camera tokens, so attention adds nothing");
    }

    #[test]
    fn rg_attn_fuses_only_inside_the_sector_and_gradients_flow() {
        let dev = Device::Cpu;
        let vars = candle_nn::VarMap::new();
        let vb = VarBuilder::from_varmap(&vars, candle_core::DType::F32, &dev);
        let g = BevGeometry {
            x_min: -12.8,
            y_min: -6.4,
            cell_m: 0.8,
            width: 32,
            height: 16,
        };
        for pe in [
            PositionalEncoding::None,
            PositionalEncoding::Learnable,
            PositionalEncoding::DepthHeight,
        ] {
            let m = RgAttn::new(16, 4, 16, 6, 8, pe, vb.pp(format!("{pe:?}"))).unwrap();
            let fbev =
                candle_core::Var::from_tensor(&Tensor::randn(0f32, 1.0, (2, 16, 16, 32), &dev).unwrap()).unwrap();
            let fcam = candle_core::Var::from_tensor(&Tensor::randn(0f32, 1.0, (2, 4, 6, 10), &dev).unwrap()).unwrap();
            let s = SectorGeometry::new(&camera(0.0, 0.0, 0.0), 10, 16, 14.3);
            let sector = SectorSamplers::new(s, &g, &dev).unwrap();
            let res = m.fuse(fbev.as_tensor(), fcam.as_tensor(), &sector, None).unwrap();
            assert_eq!(res.dims(), &[2, 16, 16, 32]);
            // Behind the camera (x < 0) nothing is added.
            let behind = crate::test_support::max_abs(&res.narrow(3, 0, 14).unwrap());
            assert_eq!(behind, 0.0);
            let ahead = crate::test_support::max_abs(&res.narrow(3, 20, 12).unwrap());
            assert!(ahead > 0.0);
            let grads = (fbev.as_tensor() + &res)
                .unwrap()
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            for (name, v) in vars
                .data()
                .lock()
                .unwrap()
                .iter()
                .filter(|(n, _)| n.starts_with(&format!("{pe:?}")))
            {
                let gn = grads.get(v.as_tensor()).unwrap_or_else(|| panic!("no grad for {name}"));
                assert!(
                    gn.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap() > 0.0,
                    "{name}"
                );
            }
            assert!(grads.get(fcam.as_tensor()).is_some());
        }
    }
}
