//! The learned cooperative architectures of the paper and its baselines,
//! one model type with the arch deciding where RG-Attn and pyramid fusion
//! sit (the paper's Fig. 4):
//!
//! - `single_lc`: ego LiDAR F_bev + RG-Attn of the ego's cameras, no cooperation.
//! - `pyramid_lidar`: HEAL-style pyramid fusion of every LiDAR agent's
//!   multi-scale BEV (the strongest LiDAR-only baseline).
//! - `ptp` (Paint-To-Puzzle): RG-Attn of each LC agent's own cameras on its
//!   full-resolution BEV level, then pyramid fusion; camera-only agents are
//!   excluded.
//! - `coscoco` (Co-Sketching-Co-Coloring): pyramid fusion of the LiDAR
//!   agents, then RG-Attn of every camera of every agent (camera-only
//!   agents included) onto the fused ego BEV with inter-agent geometry.
//! - `prgaf` (Pyramid-RG-Attn Fusion): RG-Attn at every pyramid level of
//!   each LC agent (camera features pooled to the level's scale), then the
//!   occupancy-weighted fusion.
//!
//! The per-agent LiDAR encoder is the single-agent detector's PFN and
//! backbone levels (same variable names, so `single_lidar` weights
//! initialise it); all agents share one encoder, as in the paper's
//! homogeneous-encoder setting.

use crate::anchors::{Targets, anchors, assign};
use crate::boxes::{Box3, Detection};
use crate::camera::{COLUMN_CLASSES, CameraEncoder, ColumnHead};
use crate::config::{ModelConfig, cumulative_strides};
use crate::coop_input::{AgentInput, CameraInput};
use crate::head::{AnchorHead, HeadOutput, LossParts, detection_loss, postprocess};
use crate::losses::focal_loss_sum;
use crate::occupancy::occupancy_targets;
use crate::pillars::pillarise;
use crate::pointpillar::{BevBackbone, PillarFeatureNet, PillarTensors};
use crate::pyramid::{OCCUPANCY_WEIGHTS, OccupancyLogits, PyramidFusion};
use crate::rg_attn::{DropoutMask, PositionalEncoding, RgAttn, SectorCamera, SectorGeometry};
use crate::warp::{BevGeometry, warp_sampler};
use candle_core::{Device, Result, Tensor};
use candle_nn::VarBuilder;
use nalgebra::Isometry3;
use sim::scenario::DetectorArch;

/// Attention heads of every RG-Attn (the paper's 8).
pub const RG_HEADS: usize = 8;
/// Weight of the camera encoder's per-column auxiliary loss.
pub const COLUMN_LOSS_WEIGHT: f64 = 0.2;

/// The learned architectures: the subset of [`DetectorArch`] that
/// `CoopDetector` implements (the baselines run on `LidarDetector`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CoopArch {
    SingleLc,
    PyramidLidar,
    Ptp,
    CosCoco,
    Prgaf,
}

impl CoopArch {
    pub const ALL: [CoopArch; 5] = [
        CoopArch::SingleLc,
        CoopArch::PyramidLidar,
        CoopArch::Ptp,
        CoopArch::CosCoco,
        CoopArch::Prgaf,
    ];

    /// The project-wide architecture this learned model is.
    pub fn arch(self) -> DetectorArch {
        match self {
            CoopArch::SingleLc => DetectorArch::SingleLc,
            CoopArch::PyramidLidar => DetectorArch::PyramidLidar,
            CoopArch::Ptp => DetectorArch::Ptp,
            CoopArch::CosCoco => DetectorArch::Coscoco,
            CoopArch::Prgaf => DetectorArch::Prgaf,
        }
    }

    /// The learned model of `arch`, if it is one (the baselines reuse the single-agent detector).
    pub fn of(arch: DetectorArch) -> Option<CoopArch> {
        Self::ALL.into_iter().find(|a| a.arch() == arch)
    }

    /// The name in weight metadata and file names (`DetectorArch::name`).
    pub fn name(self) -> &'static str {
        self.arch().name()
    }

    pub fn uses_cameras(self) -> bool {
        !matches!(self, CoopArch::PyramidLidar)
    }

    /// The sensor mix the arch trains and validates on: every agent with
    /// every sensor it uses (the paper's LC+LC; L+L for LiDAR-only archs).
    pub fn training_mix(self) -> crate::coop_input::SensorMix {
        use crate::coop_input::{Modality, SensorMix};
        if self.uses_cameras() {
            SensorMix::FULL
        } else {
            SensorMix {
                ego: Modality::L,
                others: Some(Modality::L),
            }
        }
    }

    pub fn cooperative(self) -> bool {
        !matches!(self, CoopArch::SingleLc)
    }

    /// Where the arch runs RG-Attn (see [`RgPlacement`]).
    fn rg_placement(self) -> RgPlacement {
        match self {
            CoopArch::SingleLc => RgPlacement::EgoBev,
            CoopArch::PyramidLidar => RgPlacement::Nowhere,
            CoopArch::Ptp => RgPlacement::OwnLevel0,
            CoopArch::Prgaf => RgPlacement::OwnLevels,
            CoopArch::CosCoco => RgPlacement::FusedMap,
        }
    }

    /// Pyramid levels that get RG-Attn before fusion (per agent).
    fn intra_levels(self, n: usize) -> Vec<usize> {
        match self.rg_placement() {
            RgPlacement::OwnLevel0 => vec![0],
            RgPlacement::OwnLevels => (0..n).collect(),
            RgPlacement::Nowhere | RgPlacement::EgoBev | RgPlacement::FusedMap => Vec::new(),
        }
    }
}

/// Where an arch runs RG-Attn (the paper's Fig. 4): the one thing that tells
/// the learned archs' forward passes apart. Everything else in
/// [`CoopDetector::forward`] is shared: the encoders, the channel codec on
/// the partners' level-0 maps, pyramid fusion and the head.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum RgPlacement {
    /// pyramid_lidar: no cameras, so no RG-Attn.
    Nowhere,
    /// single_lc: the ego's cameras onto its own F_bev; no cooperation.
    EgoBev,
    /// ptp: each LiDAR+camera agent's own cameras onto its own level-0 map,
    /// before pyramid fusion (a partner paints before it sends).
    OwnLevel0,
    /// prgaf: each LiDAR+camera agent's own cameras onto every one of its
    /// own pyramid levels, before pyramid fusion.
    OwnLevels,
    /// coscoco: every camera of every agent (camera-only agents included)
    /// onto the fused ego map, after pyramid fusion.
    FusedMap,
}

/// One RG-Attn with the BEV grid it works on.
#[derive(Debug, Clone)]
struct RgSite {
    attn: RgAttn,
    bev: BevGeometry,
    /// F_cam is average-pooled by this factor first (PRGAF's coarser levels).
    pool: usize,
}

/// What one agent puts on the channel for a learned arch
/// ([`CoopDetector::agent_features`]).
#[derive(Debug, Clone)]
pub struct AgentFeatures {
    /// Level-0 map [1, C0, H, W] in the agent's frame (None: no LiDAR used).
    pub level0: Option<Tensor>,
    /// F_cam [1, C2, H2, W2] per camera, in the agent's camera order, when
    /// the receiver needs them.
    pub cameras: Vec<Tensor>,
}

/// The model.
#[derive(Debug, Clone)]
pub struct CoopDetector {
    pub cfg: ModelConfig,
    pub arch: CoopArch,
    pub pe: PositionalEncoding,
    pfn: PillarFeatureNet,
    backbone: BevBackbone,
    camera: Option<CameraEncoder>,
    column_head: Option<ColumnHead>,
    /// single_lc and coscoco: one site on F_bev / the fused map; ptp: level 0; prgaf: every level.
    rg: Vec<RgSite>,
    fusion: Option<PyramidFusion>,
    head: AnchorHead,
    anchors: Vec<Box3>,
    device: Device,
    /// The learned channel codec on every non-ego agent's shared level-0 map.
    pub codec: Option<crate::autoencoder::ChannelAutoencoder>,
    /// Everything but the codec runs in inference mode (codec training).
    pub frozen_base: bool,
    /// Where RG-Attn places F_cam's columns in the image (new models: the
    /// encoder's receptive fields; files without the key: the image span).
    pub camera_columns: crate::camera::ColumnRule,
    /// RG-Attn's sector samplers by geometry.
    samplers: crate::rg_attn::SamplerCache,
}

/// A forward pass's outputs.
pub struct CoopOutput {
    pub head: HeadOutput,
    /// Per sample, per fused LiDAR agent, per level: occupancy logits [1, 1, H_l, W_l] (agent frame).
    pub occupancy: Vec<Vec<Vec<Tensor>>>,
    /// Column logits [cameras * W2, 3] and their labels, when labels were given.
    pub columns: Option<(Tensor, Vec<u32>)>,
    /// Mean squared reconstruction error of the codec over the shared maps.
    pub codec_mse: Option<Tensor>,
    /// What every non-ego LiDAR agent puts on the channel: its level-0 map
    /// [1, C0, H, W] before the codec (empty for single_lc).
    pub shared: Vec<Tensor>,
}

impl CoopDetector {
    pub fn new(cfg: &ModelConfig, arch: CoopArch, pe: PositionalEncoding, vb: VarBuilder) -> Result<CoopDetector> {
        let strides = cumulative_strides(&cfg.levels);
        let cam = &cfg.camera;
        let c1 = cfg.bev_channels();
        let full = BevGeometry::of(&cfg.grid, strides[0]);
        let site = |c: usize, stride: usize, pool: usize, name: String| -> Result<RgSite> {
            let bev = BevGeometry::of(&cfg.grid, stride);
            Ok(RgSite {
                attn: RgAttn::new(c, cam.c2, bev.height, cam.h2 / pool, RG_HEADS, pe, vb.pp(name))?,
                bev,
                pool,
            })
        };
        let rg = match arch.rg_placement() {
            RgPlacement::Nowhere => Vec::new(),
            RgPlacement::EgoBev | RgPlacement::FusedMap => vec![site(c1, strides[0], 1, "rg".into())?],
            RgPlacement::OwnLevel0 | RgPlacement::OwnLevels => arch
                .intra_levels(cfg.levels.len())
                .into_iter()
                .map(|l| {
                    site(
                        cfg.levels[l].channels,
                        strides[l],
                        strides[l] / strides[0],
                        format!("rg{l}"),
                    )
                })
                .collect::<Result<_>>()?,
        };
        debug_assert!(rg.iter().all(|s| s.bev.width > 0 && full.width > 0));
        let backbone = if arch.cooperative() {
            BevBackbone::encoder(cfg, vb.pp("backbone"))?
        } else {
            BevBackbone::new(cfg, vb.pp("backbone"))?
        };
        let fusion = if arch.cooperative() {
            Some(PyramidFusion::new(&cfg.levels, cfg.up_channels, c1, vb.pp("fusion"))?)
        } else {
            None
        };
        let (camera, column_head) = if arch.uses_cameras() {
            (
                Some(CameraEncoder::new(cam, vb.pp("camera"))?),
                Some(ColumnHead::new(cam.c2, vb.pp("column_head"))?),
            )
        } else {
            (None, None)
        };
        Ok(CoopDetector {
            pfn: PillarFeatureNet::new(cfg, vb.pp("pfn"))?,
            backbone,
            camera,
            column_head,
            rg,
            fusion,
            head: AnchorHead::new(c1, vb.pp("head"))?,
            anchors: anchors(cfg),
            cfg: cfg.clone(),
            arch,
            pe,
            device: vb.device().clone(),
            codec: None,
            frozen_base: false,
            camera_columns: crate::camera::ColumnRule::default(),
            samplers: Default::default(),
        })
    }

    /// Sets the pyramid fusion's softmax temperature (see
    /// [`PyramidFusion::temperature`]); archs without fusion ignore it.
    pub fn with_fusion_temperature(mut self, t: f64) -> CoopDetector {
        if let Some(f) = self.fusion.as_mut() {
            f.temperature = t;
        }
        self
    }

    /// The pyramid fusion's softmax temperature (None: no fusion).
    pub fn fusion_temperature(&self) -> Option<f64> {
        self.fusion.as_ref().map(|f| f.temperature)
    }

    /// Metadata key of a delay-aware fusion (its value [`DELAY_AWARE`]);
    /// files without it were trained before delay awareness.
    pub const DELAY_METADATA_KEY: &'static str = "fusion_staleness";

    /// Makes the pyramid fusion delay-aware (variables `fusion.stale_rate{l}`,
    /// [`PyramidFusion::with_delay_awareness`]); archs without fusion are
    /// refused.
    pub fn with_delay_awareness(mut self, vb: VarBuilder) -> Result<CoopDetector> {
        let Some(f) = self.fusion.take() else {
            return Err(candle_core::Error::Msg(format!(
                "{}: no pyramid fusion to make delay-aware",
                self.arch.name()
            )));
        };
        self.fusion = Some(f.with_delay_awareness(vb.pp("fusion"))?);
        Ok(self)
    }

    /// Whether the fusion lowers a stale partner's weight ([`AgentInput::staleness_s`]).
    pub fn delay_aware(&self) -> bool {
        self.fusion.as_ref().is_some_and(PyramidFusion::delay_aware)
    }

    /// The fusion's learned logit penalty per second of staleness, per
    /// level (empty: not delay-aware).
    pub fn stale_rates(&self) -> Result<Vec<f64>> {
        let Some(f) = self.fusion.as_ref().filter(|f| f.delay_aware()) else {
            return Ok(Vec::new());
        };
        (0..self.cfg.levels.len())
            .map(|l| f.stale_rate(l).map(|r| r.unwrap_or(0.0)))
            .collect()
    }

    /// Adds the learned channel codec (variables under `codec.`) at `ratio`,
    /// its decoder ending in `output`.
    pub fn with_codec(
        mut self,
        ratio: usize,
        output: crate::autoencoder::DecoderOutput,
        vb: VarBuilder,
    ) -> Result<CoopDetector> {
        if !self.arch.cooperative() {
            candle_core::bail!("{}: shares nothing, so it has no channel codec", self.arch.name());
        }
        self.codec = Some(crate::autoencoder::ChannelAutoencoder::new(
            self.cfg.levels[0].channels,
            ratio,
            output,
            vb.pp("codec"),
        )?);
        Ok(self)
    }

    pub fn anchors(&self) -> &[Box3] {
        &self.anchors
    }

    /// The name a single-agent weight file gives the variable `name` of this
    /// model, when it has one (initialisation from `single_lidar`).
    pub fn single_lidar_name(&self, name: &str) -> Option<String> {
        if name.starts_with("pfn.") || name.starts_with("backbone.level") || name.starts_with("head.") {
            return Some(name.to_string());
        }
        if !self.arch.cooperative() && name.starts_with("backbone.up") {
            return Some(name.to_string());
        }
        // The pyramid's neck plays the single-agent backbone's neck.
        name.strip_prefix("fusion.up").map(|rest| format!("backbone.up{rest}"))
    }

    /// Which agents the arch uses, and how: (LiDAR BEV taken part, cameras used).
    /// An agent's LiDAR counts when it brings points or a received level-0 map.
    fn roles(&self, agents: &[AgentInput]) -> Vec<(bool, bool)> {
        agents
            .iter()
            .map(|a| {
                let l = match self.arch {
                    // single_lc runs its whole backbone at the ego: raw points only.
                    CoopArch::SingleLc => a.points.is_some(),
                    _ => a.points.is_some() || a.level0.is_some(),
                };
                let c = !a.cameras.is_empty();
                match self.arch {
                    CoopArch::SingleLc => (a.is_ego && l, a.is_ego && l && c),
                    CoopArch::PyramidLidar => (l, false),
                    CoopArch::Ptp | CoopArch::Prgaf => (l, l && c),
                    CoopArch::CosCoco => (l, c),
                }
            })
            .collect()
    }

    /// Checks a frame's agents can be used: the arch needs at least one LiDAR
    /// it can fuse (single_lc: the ego's). Agents it cannot use are left out,
    /// as the paper does (ptp/prgaf drop camera-only agents).
    pub fn check(&self, agents: &[AgentInput]) -> std::result::Result<(), String> {
        let roles = self.roles(agents);
        if !roles.iter().any(|r| r.0) {
            return Err(match self.arch {
                CoopArch::SingleLc => format!(
                    "{}: the ego brings no LiDAR (single_lc needs the ego's LiDAR BEV)",
                    self.arch.name()
                ),
                _ => format!(
                    "{}: no agent brings a LiDAR; the architecture builds its BEV from LiDAR (camera-only frames are not supported)",
                    self.arch.name()
                ),
            });
        }
        Ok(())
    }

    /// What an agent computes before the channel (inference mode): its
    /// level-0 map (ptp and prgaf: with its own cameras painted in by
    /// RG-Attn), before any codec, and the camera features the receiver
    /// still needs (coscoco: every camera, for Co-Coloring at the ego;
    /// prgaf: for RG-Attn at the coarser levels; single_lc: the ego's).
    /// Feeding these back as [`AgentInput::level0`] and
    /// [`CameraInput::features`] gives the same detections as raw inputs.
    pub fn agent_features(&self, agent: &AgentInput) -> Result<AgentFeatures> {
        let (lidar, cams) = self.roles(std::slice::from_ref(agent))[0];
        // single_lc shares no map: its backbone runs whole at the ego.
        let lidar = lidar && self.arch.cooperative();
        let fcam: Vec<Tensor> = match (&self.camera, cams) {
            (Some(enc), true) => agent
                .cameras
                .iter()
                .map(|c| self.camera_features(enc, c))
                .collect::<Result<_>>()?,
            _ => Vec::new(),
        };
        // The level-0 step of `forward` for one raw cloud, through the same methods.
        let level0 = match agent.points.as_deref().filter(|_| lidar) {
            None => None,
            Some(points) => {
                let canvas = self.pillar_canvas(&[points], false)?;
                let base = self.backbone.level_t(0, &canvas, false)?;
                Some(self.paint_own(0, &base, fcam.iter().zip(&agent.cameras), None)?)
            }
        };
        let share_cameras = matches!(self.arch, CoopArch::CosCoco | CoopArch::Prgaf | CoopArch::SingleLc);
        Ok(AgentFeatures {
            level0,
            cameras: if share_cameras { fcam } else { Vec::new() },
        })
    }

    /// The level-0 map's shape (channels, height, width): what a sender's
    /// `bev_features` must scatter into.
    pub fn level0_shape(&self) -> (usize, usize, usize) {
        let g = BevGeometry::of(&self.cfg.grid, cumulative_strides(&self.cfg.levels)[0]);
        (self.cfg.levels[0].channels, g.height, g.width)
    }

    /// The sender's own confidence that each level-0 cell is occupied,
    /// sigmoid of the pyramid's level-0 occupancy head on `level0` ([1, C0,
    /// H, W], as [`Self::agent_features`] gives it): flat `H x W`, row-major.
    /// What confidence-selected sparse sharing ranks cells by.
    pub fn level0_confidence(&self, level0: &Tensor) -> Result<Vec<f32>> {
        let fusion = self
            .fusion
            .as_ref()
            .ok_or_else(|| candle_core::Error::Msg(format!("{} fuses no maps", self.arch.name())))?;
        candle_nn::ops::sigmoid(&fusion.occupancy(0, level0)?)?
            .flatten_all()?
            .to_vec1::<f32>()
    }

    /// F_cam [1, C2, H2, W2] of one camera: received, or encoded from its image.
    fn camera_features(&self, enc: &CameraEncoder, cam: &CameraInput) -> Result<Tensor> {
        match (&cam.features, &cam.image) {
            (Some(f), _) => Ok(f.clone()),
            (None, Some(img)) => enc.forward_t(&img.unsqueeze(0)?, false),
            (None, None) => candle_core::bail!("a camera with neither an image nor received features"),
        }
    }

    /// The intra-agent RG-Attn site of pyramid level `l` (ptp: level 0; prgaf: every level).
    fn intra_site(&self, l: usize) -> Option<&RgSite> {
        let intra = self.arch.intra_levels(self.cfg.levels.len());
        intra.iter().position(|&i| i == l).map(|k| &self.rg[k])
    }

    /// RG-Attn of one camera (F_cam [1, C2, H2, W2], pooled to the site's
    /// scale here) onto `map`, the camera's pose given in the map's frame by
    /// `target_from_agent`: the residual term.
    fn rg_camera(
        &self,
        site: &RgSite,
        map: &Tensor,
        fcam: &Tensor,
        cam: &CameraInput,
        target_from_agent: &Isometry3<f64>,
        drop: Option<&mut DropoutMask>,
    ) -> Result<Tensor> {
        let (_, _, _, w2) = fcam.dims4()?;
        let geom = SectorGeometry::new(
            &SectorCamera {
                optical_to_target: target_from_agent * cam.optical_to_agent,
                width: cam.width,
                fx: cam.fx,
                cx: cam.cx,
                columns: self
                    .camera_columns
                    .placement(&self.cfg.camera, cam.width, w2, site.pool),
            },
            w2 / site.pool,
            site.bev.height,
            // R of the sampling configuration: half the BEV diagonal.
            self.cfg.grid.half_diagonal(),
        );
        let samplers = self.samplers.get(geom, &site.bev, &self.device)?;
        let f = if site.pool > 1 {
            fcam.avg_pool2d(site.pool)?
        } else {
            fcam.clone()
        };
        site.attn.fuse(map, &f, &samplers, drop)
    }

    /// `map` plus the RG-Attn residual of every camera in `cams` (F_cam, the
    /// camera, its agent's pose in the map's frame), added in the order
    /// given (which fixes the dropout draws and the float sums). Every
    /// camera attends to `map` as it came in, not to what the cameras
    /// before it added.
    fn paint<'c>(
        &self,
        site: &RgSite,
        map: &Tensor,
        cams: impl IntoIterator<Item = (&'c Tensor, &'c CameraInput, &'c Isometry3<f64>)>,
        mut drop: Option<&mut DropoutMask>,
    ) -> Result<Tensor> {
        let mut out = map.clone();
        for (fcam, cam, pose) in cams {
            out = (out + self.rg_camera(site, map, fcam, cam, pose, drop.as_deref_mut())?)?;
        }
        Ok(out)
    }

    /// One agent's own map at pyramid level `l` with its own cameras painted
    /// in, in its own frame: the intra-agent RG-Attn of ptp (level 0) and
    /// prgaf (every level). Levels without a site come back as they are.
    /// The sender ([`Self::agent_features`]) and the receiver
    /// ([`Self::forward`] on raw inputs) both paint through here, so a
    /// received map matches one the ego would have painted itself.
    fn paint_own<'c>(
        &self,
        l: usize,
        map: &Tensor,
        cams: impl IntoIterator<Item = (&'c Tensor, &'c CameraInput)>,
        drop: Option<&mut DropoutMask>,
    ) -> Result<Tensor> {
        let Some(site) = self.intra_site(l) else {
            return Ok(map.clone());
        };
        let own = Isometry3::identity();
        self.paint(site, map, cams.into_iter().map(|(f, c)| (f, c, &own)), drop)
    }

    /// The forward pass over a batch of frames (each a list of agents, ego first).
    /// Agents may bring raw inputs or what crossed the channel
    /// ([`Self::agent_features`]); the codec runs only on raw inputs (it
    /// stands for the channel, which received features already went through).
    ///
    /// One method per step. The archs share every step but the RG-Attn
    /// sites (`RgPlacement`): single_lc paints the ego's F_bev and stops
    /// there; ptp and prgaf paint each agent's own levels before fusion
    /// (`own_rg`); coscoco paints the fused map (`co_coloring`);
    /// pyramid_lidar paints nothing.
    pub fn forward(
        &self,
        frames: &[Vec<AgentInput>],
        train: bool,
        mut drop: Option<&mut DropoutMask>,
    ) -> Result<CoopOutput> {
        let codec_train = train;
        let train = train && !self.frozen_base;
        if self.frozen_base {
            drop = None;
        }
        let batch = self.batch(frames)?;
        let canvas = (!batch.clouds.is_empty())
            .then(|| self.pillar_canvas(&batch.clouds, train))
            .transpose()?;
        let cams = self.encode_cameras(&batch, train)?;
        // single_lc: the ego alone, RG-Attn on its own F_bev, no fusion.
        if !self.arch.cooperative() {
            let maps = self.ego_bev(&batch, &cams, canvas, train, drop)?;
            return self.head_output(maps, vec![Vec::new(); frames.len()], cams.columns, None, Vec::new());
        }
        let x = self.level0_maps(&batch, canvas.as_ref(), train)?;
        // ptp, prgaf: each agent's cameras onto its own level 0.
        let x = self.own_rg(0, x, &batch, &cams, drop.as_deref_mut())?;
        let shared = self.partner_maps(&batch, &x)?;
        let (x, codec_mse) = self.channel_codec(&batch, x, codec_train)?;
        let x = self.channel_selection(&batch, x)?;
        // prgaf: each agent's cameras onto each of its coarser levels too.
        let levels = self.pyramid_levels(x, &batch, &cams, train, drop.as_deref_mut())?;
        let mut maps = Vec::with_capacity(frames.len());
        let mut occupancy = Vec::with_capacity(frames.len());
        for s in 0..frames.len() {
            let (map, occ) = self.pyramid_fusion(&batch, s, &levels, train)?;
            // coscoco: every camera onto the fused map.
            maps.push(self.co_coloring(&batch, s, &cams, map, drop.as_deref_mut())?);
            occupancy.push(occ);
        }
        self.head_output(maps, occupancy, cams.columns, codec_mse, shared)
    }

    /// Which agents of every frame take part (checked: each frame has a
    /// LiDAR the arch can use) and where each LiDAR agent sits in the
    /// batched tensors, so that the encoders run once over the whole batch.
    fn batch<'a>(&self, frames: &'a [Vec<AgentInput>]) -> Result<Batch<'a>> {
        let roles: Vec<Vec<(bool, bool)>> = frames.iter().map(|f| self.roles(f)).collect();
        for f in frames {
            self.check(f).map_err(candle_core::Error::msg)?;
        }
        let mut clouds: Vec<&[[f32; 4]]> = Vec::new();
        let mut lidar_of: Vec<Vec<Option<usize>>> = Vec::new();
        let mut cloud_of: Vec<Option<usize>> = Vec::new();
        for (f, r) in frames.iter().zip(&roles) {
            let mut v = Vec::new();
            for (a, &(l, _)) in f.iter().zip(r) {
                if !l {
                    v.push(None);
                    continue;
                }
                v.push(Some(cloud_of.len()));
                match (&a.level0, &a.points) {
                    (Some(_), _) if self.arch.cooperative() => cloud_of.push(None),
                    (_, Some(p)) => {
                        cloud_of.push(Some(clouds.len()));
                        clouds.push(p);
                    }
                    _ => unreachable!("roles: a LiDAR agent brings points or a level-0 map"),
                }
            }
            lidar_of.push(v);
        }
        Ok(Batch {
            frames,
            roles,
            lidar_of,
            cloud_of,
            clouds,
        })
    }

    /// The PFN's pseudo-image canvas of raw clouds, batched in their order.
    /// A sender ([`Self::agent_features`]) runs it on its one cloud.
    fn pillar_canvas(&self, clouds: &[&[[f32; 4]]], train: bool) -> Result<Tensor> {
        let batch = pillarise(&self.cfg.grid, self.cfg.max_points_per_pillar, clouds);
        self.pfn.forward_t(&PillarTensors::new(&batch, &self.device)?, train)
    }

    /// The camera encoder on every used image of the batch at once;
    /// received features as they are. The column head's logits come along
    /// when every used camera brought an image with labels and the pass
    /// trains.
    fn encode_cameras(&self, batch: &Batch, train: bool) -> Result<CameraFeatures> {
        let mut images = Vec::new();
        let mut cams_of: Vec<Vec<Vec<usize>>> = Vec::new();
        let mut source: Vec<std::result::Result<usize, Tensor>> = Vec::new();
        let mut labels: Vec<u32> = Vec::new();
        let mut all_labelled = true;
        for (f, r) in batch.frames.iter().zip(&batch.roles) {
            let mut v = Vec::new();
            for (a, &(_, c)) in f.iter().zip(r) {
                let mut ks = Vec::new();
                if c {
                    for cam in &a.cameras {
                        ks.push(source.len());
                        match (&cam.features, &cam.image) {
                            (Some(feat), _) => {
                                source.push(Err(feat.clone()));
                                all_labelled = false;
                            }
                            (None, Some(img)) => {
                                source.push(Ok(images.len()));
                                images.push(img.clone());
                                match &cam.column_labels {
                                    Some(l) => labels.extend(l),
                                    None => all_labelled = false,
                                }
                            }
                            (None, None) => candle_core::bail!(
                                "agent `{}`: a camera with neither an image nor received features",
                                a.name
                            ),
                        }
                    }
                }
                v.push(ks);
            }
            cams_of.push(v);
        }
        let encoded = match (&self.camera, images.is_empty()) {
            (Some(enc), false) => Some(enc.forward_t(&Tensor::stack(&images, 0)?, train)?),
            _ => None,
        };
        let columns = match (&encoded, &self.column_head) {
            (Some(fc), Some(h)) if all_labelled && train => Some((h.forward(fc)?, labels)),
            _ => None,
        };
        let fcams: Vec<Tensor> = source
            .into_iter()
            .map(|s| match s {
                Ok(i) => encoded.as_ref().expect("images were encoded").narrow(0, i, 1),
                Err(t) => Ok(t),
            })
            .collect::<Result<_>>()?;
        Ok(CameraFeatures {
            cams_of,
            fcams,
            columns,
        })
    }

    /// single_lc, which does not cooperate: the ego's whole backbone (its
    /// own neck, no pyramid fusion), then RG-Attn of the ego's cameras on
    /// that F_bev.
    fn ego_bev(
        &self,
        batch: &Batch,
        cams: &CameraFeatures,
        canvas: Option<Tensor>,
        train: bool,
        mut drop: Option<&mut DropoutMask>,
    ) -> Result<Vec<Tensor>> {
        let canvas = canvas.expect("checked: the ego brings points");
        let (_, bev) = self.backbone.forward_t(&canvas, train)?;
        let own = Isometry3::identity();
        let mut maps = Vec::with_capacity(batch.frames.len());
        for (s, f) in batch.frames.iter().enumerate() {
            let ego = f.iter().position(|a| a.is_ego).unwrap_or(0);
            let slot = batch.lidar_of[s][ego].expect("checked: the ego has a LiDAR");
            let base = bev.narrow(0, batch.cloud_of[slot].expect("single_lc: raw points"), 1)?;
            let ego_cams = cams.of_agent(s, ego, &f[ego]).map(|(fc, c)| (fc, c, &own));
            maps.push(self.paint(&self.rg[0], &base, ego_cams, drop.as_deref_mut())?);
        }
        Ok(maps)
    }

    /// Every LiDAR agent's level-0 map [slots, C0, H, W] by slot: backbone
    /// level 0 on the raw clouds' canvas (one pass), or the map it sent.
    fn level0_maps(&self, batch: &Batch, canvas: Option<&Tensor>, train: bool) -> Result<Tensor> {
        let x0 = match canvas {
            Some(c) => Some(self.backbone.level_t(0, c, train)?),
            None => None,
        };
        let mut per: Vec<Tensor> = Vec::with_capacity(batch.cloud_of.len());
        for (_, _, agent, slot) in batch.lidar_agents() {
            debug_assert_eq!(slot, per.len());
            per.push(match batch.cloud_of[slot] {
                Some(c) => x0.as_ref().expect("raw clouds were encoded").narrow(0, c, 1)?,
                None => agent.level0.clone().expect("a received level-0 map"),
            });
        }
        Tensor::cat(&per, 0)
    }

    /// Intra-agent RG-Attn at pyramid level `l` (ptp: level 0; prgaf: every
    /// level; other archs: `x` as it is): each LiDAR+camera agent's own
    /// cameras onto its own slot of `x` ([`Self::paint_own`]). A received
    /// level-0 map is left alone: its sender painted it.
    fn own_rg(
        &self,
        l: usize,
        x: Tensor,
        batch: &Batch,
        cams: &CameraFeatures,
        mut drop: Option<&mut DropoutMask>,
    ) -> Result<Tensor> {
        if self.intra_site(l).is_none() {
            return Ok(x);
        }
        let mut per = batch.slots(&x)?;
        for (s, a, agent, n) in batch.lidar_agents() {
            if l == 0 && batch.cloud_of[n].is_none() {
                continue;
            }
            per[n] = self.paint_own(l, &per[n], cams.of_agent(s, a, agent), drop.as_deref_mut())?;
        }
        Tensor::cat(&per, 0)
    }

    /// What every non-ego LiDAR agent puts on the channel: its slot of the
    /// (painted) level-0 maps, before the codec ([`CoopOutput::shared`]).
    fn partner_maps(&self, batch: &Batch, x: &Tensor) -> Result<Vec<Tensor>> {
        batch
            .lidar_agents()
            .filter(|(_, _, agent, _)| !agent.is_ego)
            .map(|(_, _, _, n)| x.narrow(0, n, 1))
            .collect()
    }

    /// The channel, when the model has a codec: every non-ego agent's raw
    /// level-0 map through encode and decode, with the mean squared
    /// reconstruction error over them. The codec sees the maps detached, so
    /// its loss trains only the codec; received maps already crossed.
    fn channel_codec(&self, batch: &Batch, x: Tensor, train: bool) -> Result<(Tensor, Option<Tensor>)> {
        let Some(codec) = &self.codec else {
            return Ok((x, None));
        };
        let mut per = batch.slots(&x)?;
        let mut errs = Vec::new();
        for (_, n) in batch.computed_partners() {
            let sent = per[n].detach();
            let back = codec.decode(&codec.encode(&sent, train)?, train)?;
            errs.push((&back - &sent)?.sqr()?.mean_all()?);
            per[n] = back;
        }
        let codec_mse = if errs.is_empty() {
            None
        } else {
            let k = errs.len() as f64;
            Some((Tensor::stack(&errs, 0)?.sum_all()? / k)?)
        };
        Ok((Tensor::cat(&per, 0)?, codec_mse))
    }

    /// Confidence selection as the channel applies it: every partner whose
    /// input asks for it (`AgentInput::keep_fraction`) and whose map was
    /// computed here keeps only its most confident level-0 cells
    /// ([`Self::level0_confidence`], the ranking detached: which cells go
    /// is not differentiated, the values that go are), zero elsewhere, as
    /// the receiver scatters a sparse map.
    fn channel_selection(&self, batch: &Batch, x: Tensor) -> Result<Tensor> {
        let selected: Vec<(usize, f64)> = batch
            .computed_partners()
            .filter_map(|(agent, n)| agent.keep_fraction.map(|f| (n, f)))
            .collect();
        if selected.is_empty() {
            return Ok(x);
        }
        let mut per = batch.slots(&x)?;
        for (n, fraction) in selected {
            let (_, _, h, w) = per[n].dims4()?;
            let confidence = self.level0_confidence(&per[n].detach())?;
            let keep =
                crate::selection::most_confident(&confidence, crate::selection::cells_of_fraction(fraction, h * w));
            let mut mask = vec![0f32; h * w];
            for i in keep {
                mask[i as usize] = 1.0;
            }
            let mask = Tensor::from_vec(mask, (1, 1, h, w), x.device())?;
            per[n] = per[n].broadcast_mul(&mask)?;
        }
        Tensor::cat(&per, 0)
    }

    /// Every LiDAR agent's pyramid: level 0 as given, then each coarser
    /// backbone level on the one before, with intra-agent RG-Attn at every
    /// level (prgaf; [`Self::own_rg`]). All agents run in one batch.
    fn pyramid_levels(
        &self,
        x0: Tensor,
        batch: &Batch,
        cams: &CameraFeatures,
        train: bool,
        mut drop: Option<&mut DropoutMask>,
    ) -> Result<Vec<Tensor>> {
        let mut levels = vec![x0];
        for l in 1..self.backbone.num_levels() {
            let x = self.backbone.level_t(l, &levels[l - 1], train)?;
            levels.push(self.own_rg(l, x, batch, cams, drop.as_deref_mut())?);
        }
        Ok(levels)
    }

    /// Frame `s`'s pyramid fusion: its LiDAR agents' levels, partners warped
    /// into the ego frame, fused by occupancy weights and run through the
    /// neck. Returns the fused map [1, C1, H, W] and the occupancy logits
    /// per agent and level.
    fn pyramid_fusion(
        &self,
        batch: &Batch,
        s: usize,
        levels: &[Tensor],
        train: bool,
    ) -> Result<(Tensor, OccupancyLogits)> {
        let strides = cumulative_strides(&self.cfg.levels);
        let fusion = self.fusion.as_ref().expect("cooperative archs have a fusion");
        let mut per_agent = Vec::new();
        let mut warps = Vec::new();
        let mut staleness = Vec::new();
        for (a, agent) in batch.frames[s].iter().enumerate() {
            let Some(n) = batch.lidar_of[s][a] else { continue };
            per_agent.push(levels.iter().map(|t| t.narrow(0, n, 1)).collect::<Result<Vec<_>>>()?);
            staleness.push(agent.staleness_s);
            warps.push(if agent.is_ego {
                vec![None; strides.len()]
            } else {
                let src = agent.ego_from_agent.inverse();
                strides
                    .iter()
                    .map(|&st| warp_sampler(&BevGeometry::of(&self.cfg.grid, st), &src, &self.device).map(Some))
                    .collect::<Result<Vec<_>>>()?
            });
        }
        fusion.forward(&per_agent, &warps, &staleness, train)
    }

    /// coscoco's Co-Coloring (other archs: `map` as it is): RG-Attn of every
    /// camera of every agent of frame `s`, camera-only agents included, onto
    /// the fused ego map, each camera posed through its agent's
    /// `ego_from_agent`.
    fn co_coloring(
        &self,
        batch: &Batch,
        s: usize,
        cams: &CameraFeatures,
        map: Tensor,
        drop: Option<&mut DropoutMask>,
    ) -> Result<Tensor> {
        if self.arch.rg_placement() != RgPlacement::FusedMap {
            return Ok(map);
        }
        let all = batch.frames[s].iter().enumerate().flat_map(|(a, agent)| {
            cams.of_agent(s, a, agent)
                .map(move |(fc, c)| (fc, c, &agent.ego_from_agent))
        });
        self.paint(&self.rg[0], &map, all, drop)
    }

    /// The detection head on every frame's final map, batched, and the pass's outputs.
    fn head_output(
        &self,
        maps: Vec<Tensor>,
        occupancy: Vec<OccupancyLogits>,
        columns: Option<(Tensor, Vec<u32>)>,
        codec_mse: Option<Tensor>,
        shared: Vec<Tensor>,
    ) -> Result<CoopOutput> {
        let head = self.head.forward(&Tensor::cat(&maps, 0)?)?;
        Ok(CoopOutput {
            head,
            occupancy,
            columns,
            codec_mse,
            shared,
        })
    }

    /// Training loss: detection + occupancy focal per level (0.4 / 0.2 / 0.1)
    /// + the camera column auxiliary loss. `gt[s]` are frame s's ego-frame boxes.
    pub fn loss(
        &self,
        frames: &[Vec<AgentInput>],
        gt: &[Vec<Box3>],
        drop: Option<&mut DropoutMask>,
    ) -> Result<(Tensor, CoopLossParts)> {
        let out = self.forward(frames, true, drop)?;
        let targets: Vec<Targets> = gt.iter().map(|g| assign(&self.cfg, &self.anchors, g)).collect();
        let (mut loss, det) = detection_loss(&out.head, &targets)?;
        let mut parts = CoopLossParts {
            det,
            ..Default::default()
        };
        let roles: Vec<Vec<(bool, bool)>> = frames.iter().map(|f| self.roles(f)).collect();
        let mut occ_total = 0.0;
        for (s, f) in frames.iter().enumerate() {
            let lidar_agents: Vec<&AgentInput> = f.iter().zip(&roles[s]).filter(|(_, r)| r.0).map(|(a, _)| a).collect();
            for (a, logits) in lidar_agents.iter().zip(&out.occupancy[s]) {
                let targets = occupancy_targets(&self.cfg, &self.anchors, &a.own_gt);
                for ((l, z), t) in logits.iter().enumerate().zip(targets) {
                    let npos = t.positives.max(1) as f64;
                    let n = t.labels.len();
                    let term = focal_loss_sum(
                        &z.flatten_all()?,
                        &Tensor::from_vec(t.labels, n, &self.device)?,
                        &Tensor::from_vec(t.weights, n, &self.device)?,
                        crate::head::FOCAL_ALPHA,
                        crate::head::FOCAL_GAMMA,
                    )?;
                    let term = (term * (OCCUPANCY_WEIGHTS[l.min(2)] / npos / frames.len() as f64))?;
                    occ_total += term.to_scalar::<f32>()? as f64;
                    loss = (loss + term)?;
                }
            }
        }
        parts.occupancy = occ_total;
        if let Some(mse) = &out.codec_mse {
            parts.codec_mse = mse.to_scalar::<f32>()? as f64;
            loss = (loss + mse)?;
        }
        if let Some((logits, labels)) = &out.columns {
            let n = logits.dim(0)?;
            if n == labels.len() && n > 0 {
                let (c, acc) = crate::camera::column_loss(logits, labels)?;
                let c = (c * COLUMN_LOSS_WEIGHT)?;
                parts.column = c.to_scalar::<f32>()? as f64;
                parts.column_accuracy = acc;
                loss = (loss + c)?;
            }
        }
        debug_assert_eq!(COLUMN_CLASSES, 3);
        Ok((loss, parts))
    }

    /// Detections per frame (inference mode).
    pub fn detect(&self, frames: &[Vec<AgentInput>]) -> Result<Vec<Vec<Detection>>> {
        let out = self.forward(frames, false, None)?;
        postprocess(&self.cfg, &self.anchors, &out.head)
    }
}

/// The loss's parts, for logging.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CoopLossParts {
    pub det: LossParts,
    pub occupancy: f64,
    pub column: f64,
    pub column_accuracy: f64,
    pub codec_mse: f64,
}

/// One forward pass's frames and where each agent sits in its batched
/// tensors ([`CoopDetector::forward`] runs every encoder once per batch).
struct Batch<'a> {
    frames: &'a [Vec<AgentInput>],
    /// `roles[s][a]`: (LiDAR taken part, cameras used) of agent a of frame s.
    roles: Vec<Vec<(bool, bool)>>,
    /// `lidar_of[s][a]`: agent a's slot among the batch's LiDAR agents.
    lidar_of: Vec<Vec<Option<usize>>>,
    /// `cloud_of[slot]`: the slot's index among the raw clouds (None: a received map).
    cloud_of: Vec<Option<usize>>,
    /// The raw clouds, in the order the PFN sees them.
    clouds: Vec<&'a [[f32; 4]]>,
}

impl<'a> Batch<'a> {
    /// (frame, agent index, agent, slot) of every LiDAR agent, in slot order.
    fn lidar_agents(&self) -> impl Iterator<Item = (usize, usize, &'a AgentInput, usize)> + '_ {
        self.frames.iter().enumerate().flat_map(move |(s, f)| {
            f.iter()
                .enumerate()
                .filter_map(move |(a, agent)| self.lidar_of[s][a].map(|n| (s, a, agent, n)))
        })
    }

    /// Every slot's map of the batched maps `x` ([slots, C, H, W]), [1, C, H, W] each.
    fn slots(&self, x: &Tensor) -> Result<Vec<Tensor>> {
        (0..self.cloud_of.len()).map(|n| x.narrow(0, n, 1)).collect()
    }

    /// The partners (non-ego LiDAR agents) whose level-0 map was computed
    /// here from raw points, not received: what the channel still has to
    /// carry (codec, selection). With each one's slot.
    fn computed_partners(&self) -> impl Iterator<Item = (&'a AgentInput, usize)> + '_ {
        self.lidar_agents()
            .filter(|(_, _, agent, n)| !agent.is_ego && self.cloud_of[*n].is_some())
            .map(|(_, _, agent, n)| (agent, n))
    }
}

/// The batch's F_cam after the camera encoder step.
struct CameraFeatures {
    /// `cams_of[s][a]`: indices into `fcams` of agent a's used cameras, in its camera order.
    cams_of: Vec<Vec<Vec<usize>>>,
    /// F_cam [1, C2, H2, W2] per used camera of the batch.
    fcams: Vec<Tensor>,
    /// Column logits and labels ([`CoopOutput::columns`]).
    columns: Option<(Tensor, Vec<u32>)>,
}

impl CameraFeatures {
    /// (F_cam, camera) of agent a of frame s's used cameras, in its camera order.
    fn of_agent<'c>(
        &'c self,
        s: usize,
        a: usize,
        agent: &'c AgentInput,
    ) -> impl Iterator<Item = (&'c Tensor, &'c CameraInput)> + 'c {
        self.cams_of[s][a].iter().map(|&k| &self.fcams[k]).zip(&agent.cameras)
    }
}
