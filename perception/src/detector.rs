//! The single-agent LiDAR detector: PointPillar encoder + anchor head.
//! `single_lidar` is this model; the fusion architectures reuse its parts.

use crate::anchors::{Targets, anchors, assign};
use crate::boxes::{Box3, Detection};
use crate::config::ModelConfig;
use crate::head::{AnchorHead, HeadOutput, LossParts, detection_loss, postprocess};
use crate::pillars::pillarise;
use crate::pointpillar::{BevBackbone, PillarFeatureNet, PillarTensors};
use candle_core::{Device, Result, Tensor};
use candle_nn::VarBuilder;

/// PointPillar + head, with its anchors.
#[derive(Debug, Clone)]
pub struct LidarDetector {
    pub cfg: ModelConfig,
    pfn: PillarFeatureNet,
    backbone: BevBackbone,
    head: AnchorHead,
    anchors: Vec<Box3>,
    device: Device,
}

impl LidarDetector {
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<LidarDetector> {
        Ok(LidarDetector {
            pfn: PillarFeatureNet::new(cfg, vb.pp("pfn"))?,
            backbone: BevBackbone::new(cfg, vb.pp("backbone"))?,
            head: AnchorHead::new(cfg.bev_channels(), vb.pp("head"))?,
            anchors: anchors(cfg),
            cfg: cfg.clone(),
            device: vb.device().clone(),
        })
    }

    /// Builds the detector a weight file describes (profile from its
    /// metadata) and fills it, checking that the file is for `arch`
    /// (`single_lidar`, or `early` for weights trained on merged clouds).
    pub fn load(path: &std::path::Path, arch: sim::scenario::DetectorArch) -> crate::error::Result<LidarDetector> {
        let arch = arch.name();
        let file = crate::weights::read(path)?;
        let profile = file.metadata.get("profile").cloned().unwrap_or_else(|| "cpu".into());
        let cfg = ModelConfig::by_name(&profile).ok_or_else(|| crate::error::PerceptionError::WeightsFormat {
            path: path.to_path_buf(),
            reason: format!("unknown profile `{profile}` in the metadata"),
        })?;
        let vars = candle_nn::VarMap::new();
        let det = LidarDetector::new(
            &cfg,
            VarBuilder::from_varmap(&vars, candle_core::DType::F32, &Device::Cpu),
        )?;
        crate::weights::load_into(&vars, &file, path, &[("arch", arch), ("profile", &profile)])?;
        Ok(det)
    }

    pub fn anchors(&self) -> &[Box3] {
        &self.anchors
    }

    /// F_bev [B, C1, H1, W1] of a batch of agent-frame clouds.
    pub fn bev(&self, clouds: &[&[[f32; 4]]], train: bool) -> Result<Tensor> {
        let batch = pillarise(&self.cfg.grid, self.cfg.max_points_per_pillar, clouds);
        let p = PillarTensors::new(&batch, &self.device)?;
        let canvas = self.pfn.forward_t(&p, train)?;
        Ok(self.backbone.forward_t(&canvas, train)?.1)
    }

    /// Head outputs for a batch of clouds.
    pub fn forward(&self, clouds: &[&[[f32; 4]]], train: bool) -> Result<HeadOutput> {
        self.head.forward(&self.bev(clouds, train)?)
    }

    /// Training targets for a sample's GT boxes.
    pub fn targets(&self, gt: &[Box3]) -> Targets {
        assign(&self.cfg, &self.anchors, gt)
    }

    /// The training loss of a batch.
    pub fn loss(&self, clouds: &[&[[f32; 4]]], gt: &[Vec<Box3>]) -> Result<(Tensor, LossParts)> {
        let out = self.forward(clouds, true)?;
        let targets: Vec<Targets> = gt.iter().map(|g| self.targets(g)).collect();
        detection_loss(&out, &targets)
    }

    /// Detections for a batch of clouds (inference mode).
    pub fn detect(&self, clouds: &[&[[f32; 4]]]) -> Result<Vec<Vec<Detection>>> {
        let out = self.forward(clouds, false)?;
        postprocess(&self.cfg, &self.anchors, &out)
    }
}
