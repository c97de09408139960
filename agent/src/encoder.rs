//! The agent's model stage: what late fusion and the learned architectures
//! need computed at the sender, before the channel. Late fusion: the
//! agent's own boxes. Learned archs: its level-0 BEV map (ptp and prgaf
//! with its cameras painted in) and the camera features the receiver still
//! needs, exactly what `CoopDetector::agent_features` defines. When the
//! agent's link codec starts with `autoencoder`, the map leaves as the
//! model's latent (codec id `autoencoder`, the latent's shape); the
//! receiver decodes it with the same model. A sender with
//! `model.auto_codecs` applies the lossy stage its plan picks per frame
//! itself (`plan`), tagged on the tensor; the link adds only lossless stages.

use crate::budget::{BudgetConfig, CellBudget};
use crate::feature_cache::FeatureCache;
use crate::plan::{FormLadder, Plan};
use crate::select::{CellSelector, Rule};
use candle_core::{Device, Tensor};
use perception::zoo::Model;
use sim::capture::AgentCapture;
use sim::scenario::channel::ResolvedLink;

use sim::scenario::{PayloadKind, Scenario};
use std::path::{Path, PathBuf};
use wire::{CodecId, DType, TensorSpec};

/// Values per box on the wire: x, y, z, l, w, h, yaw, score.
pub const BOX_VALUES: usize = 8;

/// Why the model stage cannot run.
#[derive(Debug, thiserror::Error)]
pub enum EncoderError {
    #[error("model.weights = {path}: {source}")]
    Weights {
        path: PathBuf,
        #[source]
        source: perception::error::PerceptionError,
    },
    #[error("agent `{agent}`: {message}")]
    Model { agent: String, message: String },
}

/// A loaded model stage for one agent.
pub struct AgentEncoder {
    model: Model,
    share: Vec<PayloadKind>,
    name: String,
    is_ego: bool,
    /// The link's codec starts with the learned autoencoder.
    autoencode: bool,
    /// Which level-0 cells leave (`model.select`; `None`: all, dense).
    /// Partners only: the ego's own map never goes on the air.
    selector: Option<CellSelector>,
    /// The forms the sender picks from per frame (`model.auto_codecs`).
    ladder: Option<FormLadder>,
    /// The weight file the model was loaded from.
    weights: PathBuf,
    /// Where the model stage's outputs are kept between runs
    /// (`v2x run --feature-cache`).
    features: Option<FeatureCache>,
}

/// Whether `agent`'s link compresses the BEV features with the model's autoencoder.
pub fn link_autoencodes(scenario: &Scenario, agent: usize) -> bool {
    let a = &scenario.agents[agent];
    !a.ego
        && scenario
            .channel
            .link_for(&a.name)
            .codec
            .first()
            .is_some_and(|c| *c == CodecId::Autoencoder)
}

impl AgentEncoder {
    /// The model stage of `agent` when the scenario's payloads need one
    /// (`None` otherwise), loaded from `weights`.
    /// The weights are the scenario's detector's (`perception::zoo::detector_weights`).
    pub fn load(scenario: &Scenario, agent: usize) -> Result<Option<AgentEncoder>, EncoderError> {
        let share = scenario.shared_by(agent);
        if !share.iter().any(|k| k.needs_model()) {
            return Ok(None);
        }
        let weights = perception::zoo::detector_weights(&scenario.model);
        let weights = weights.as_path();
        let a = &scenario.agents[agent];
        let arch = scenario.model.detector;
        let model = Model::load(arch, weights).map_err(|source| EncoderError::Weights {
            path: weights.to_path_buf(),
            source,
        })?;
        let autoencode = link_autoencodes(scenario, agent);
        if autoencode && !matches!(&model, Model::Coop(m) if m.codec.is_some()) {
            return Err(EncoderError::Model {
                agent: a.name.clone(),
                message: format!(
                    "channel codec `autoencoder`: {} holds no trained codec (train one with `v2x train --autoencoder 32`, e.g. models/dair_like/ptp_ae32.safetensors)",
                    weights.display()
                ),
            });
        }
        let auto_codecs = &scenario.model.auto_codecs;
        let ladder = match &model {
            Model::Coop(m) if !auto_codecs.is_empty() && !a.ego => {
                let (_, h, w) = m.level0_shape();
                let latent_bytes = m.codec.as_ref().map(|codec| codec.payload_bytes(h, w, 4) as u64);
                if auto_codecs.contains(&CodecId::Autoencoder) && latent_bytes.is_none() {
                    return Err(EncoderError::Model {
                        agent: a.name.clone(),
                        message: format!(
                            "model.auto_codecs names `autoencoder`: {} holds no trained codec (train one with `v2x train --autoencoder 32`)",
                            weights.display()
                        ),
                    });
                }
                Some(FormLadder::new(auto_codecs, latent_bytes))
            }
            _ => None,
        };
        Ok(Some(AgentEncoder {
            model,
            share,
            name: a.name.clone(),
            is_ego: a.ego,
            autoencode,
            selector: CellSelector::of(&scenario.model, &scenario.channel.link_for(&a.name)).filter(|_| !a.ego),
            ladder,
            weights: weights.to_path_buf(),
            features: None,
        }))
    }

    /// Keeps what the model stage makes of each capture (a learned arch's
    /// agent features, late fusion's boxes) in a [`FeatureCache`] under
    /// `dir` for `scenario`'s world as encoded by the program `program`
    /// identifies, keyed by the weight file's bytes (read again here).
    pub fn keep_features(&mut self, dir: &Path, scenario: &Scenario, program: u128) -> Result<(), EncoderError> {
        let arch = match &self.model {
            Model::Coop(m) => m.arch.name(),
            Model::Late(_) => "late",
            _ => return Ok(()),
        };
        let weights =
            std::fs::read(&self.weights).map_err(|e| self.fail(format!("{}: {e}", self.weights.display())))?;
        let cache = FeatureCache::open(dir, scenario, program, arch, &weights).map_err(|e| self.fail(e))?;
        self.features = Some(cache);
        Ok(())
    }

    /// Whether captures must render the cameras for this stage.
    pub fn uses_cameras(&self) -> bool {
        self.model.uses_cameras()
    }

    fn fail(&self, e: impl std::fmt::Display) -> EncoderError {
        EncoderError::Model {
            agent: self.name.clone(),
            message: e.to_string(),
        }
    }

    /// The model-made tensors of one capture, ready for the payload.
    pub fn encode(&self, capture: &AgentCapture) -> Result<Vec<(TensorSpec, Vec<u8>)>, EncoderError> {
        Ok(self.encode_within(capture, None, true)?.tensors)
    }

    /// The budget of the BEV cells this sender selects from its receiver
    /// reports, when the scenario asks for one (`model.budget_bytes =
    /// "auto"`): deadline from `link`, 80% of it planned, a first frame of
    /// 1/64 of the cells, at most twice the dense map (room for what else
    /// the message carries).
    pub fn cell_budget(&self, link: &ResolvedLink) -> Option<CellBudget> {
        let selector = self.selector.as_ref().filter(|s| s.rule == Rule::Auto)?;
        let Model::Coop(m) = &self.model else { return None };
        let (c, h, w) = m.level0_shape();
        let (c, cells) = (c as u64, (h * w) as u64);
        let cfg = BudgetConfig {
            deadline_us: link.deadline_us() as f64,
            margin: 0.8,
            min_bytes: selector.bytes(1, c),
            max_bytes: 2 * selector.dense_bytes(cells, c),
            first_bytes: selector.bytes(cells.div_ceil(64), c),
        };
        Some(CellBudget::new(cfg, 0))
    }

    /// [`Self::encode`], the BEV cells sized to `cell_bytes` at the lossy
    /// stage when given (the link's, or with `model.auto_codecs` the one the
    /// plan picks; the selector's own rule otherwise); the camera features
    /// left out unless `cameras` (`agent::budget::CellBudget::plan`).
    pub fn encode_within(
        &self,
        capture: &AgentCapture,
        cell_bytes: Option<u64>,
        cameras: bool,
    ) -> Result<Encoded, EncoderError> {
        let mut out = Vec::new();
        let mut bev_stage_bytes = None;
        let mut feature_cache = None;
        match &self.model {
            Model::Late(det) if self.share.contains(&PayloadKind::Boxes) => {
                let detect = || -> Result<_, EncoderError> {
                    let points = capture
                        .lidar
                        .as_ref()
                        .map(perception::sample::points_in_agent_frame)
                        .unwrap_or_default();
                    Ok(match points.is_empty() {
                        true => Vec::new(),
                        false => det.detect(&[&points]).map_err(|e| self.fail(e))?.remove(0),
                    })
                };
                let dets = match &self.features {
                    None => detect()?,
                    Some(cache) => {
                        let (value, used) = cache.boxes(capture, detect)?.split();
                        feature_cache = Some(used);
                        value
                    }
                };
                // A zero-length dimension is not allowed on the wire: no boxes is one zero-score row.
                let mut values: Vec<f32> = dets
                    .iter()
                    .flat_map(|d| {
                        let b = &d.bbox;
                        [b.x, b.y, b.z, b.l, b.w, b.h, b.yaw, d.score].map(|v| v as f32)
                    })
                    .collect();
                if values.is_empty() {
                    values = vec![0.0; BOX_VALUES];
                }
                let rows = (values.len() / BOX_VALUES) as u32;
                out.push(f32_tensor("boxes", &[rows, BOX_VALUES as u32], &values, vec![]));
            }
            Model::Coop(m) => {
                let compute = || {
                    let input = perception::coop_input::agent_input_from_capture(
                        capture,
                        &self.name,
                        self.is_ego,
                        m.arch.uses_cameras(),
                        &m.cfg.camera,
                        &Device::Cpu,
                    )
                    .map_err(|e| self.fail(e))?;
                    m.agent_features(&input).map_err(|e| self.fail(e))
                };
                let f = match &self.features {
                    None => compute()?,
                    Some(cache) => {
                        let (value, used) = cache
                            .features(capture, self.is_ego, m.arch.uses_cameras(), compute)?
                            .split();
                        feature_cache = Some(used);
                        value
                    }
                };
                if let Some(level0) = f.level0.filter(|_| self.share.contains(&PayloadKind::BevFeatures)) {
                    let (tensors, stage_bytes) = self.bev_tensors(m, &level0, cell_bytes)?;
                    out.extend(tensors);
                    bev_stage_bytes = stage_bytes;
                }
                if cameras && !f.cameras.is_empty() && self.share.contains(&PayloadKind::CameraFeatures) {
                    let all = Tensor::cat(&f.cameras, 0).map_err(|e| self.fail(e))?;
                    out.push(tensor_bytes("camera_features", &all, vec![]).map_err(|e| self.fail(e))?);
                }
            }
            _ => {}
        }
        Ok(Encoded {
            tensors: out,
            bev_stage_bytes,
            feature_cache,
        })
    }
}

/// A tensor ready for the payload: its descriptor and bytes.
pub type WireTensor = (TensorSpec, Vec<u8>);

/// What one capture's model stage made.
pub struct Encoded {
    pub tensors: Vec<WireTensor>,
    /// Bytes of the BEV map at its lossy stage (selected cells, or
    /// the dense map), for a sender that selects cells; `None` otherwise.
    pub bev_stage_bytes: Option<u64>,
    /// How the feature cache served this capture's model-stage output,
    /// when there is one.
    pub feature_cache: Option<sim::cache_dir::Cached<()>>,
}

impl AgentEncoder {
    /// The level-0 map (`level0`, [1, C, H, W]) as it leaves: the plan for
    /// `cell_bytes` (the ladder's form where the sender picks the lossy
    /// stage, else the selector sized to it), the learned codec's latent
    /// where the link or the plan asks for it, else dense or selected
    /// values, through the plan's lossy stage. With the tensors, their
    /// bytes at the lossy stage for a sender that selects cells.
    fn bev_tensors(
        &self,
        m: &perception::architectures::CoopDetector,
        level0: &Tensor,
        cell_bytes: Option<u64>,
    ) -> Result<(Vec<WireTensor>, Option<u64>), EncoderError> {
        let (_, c, h, w) = level0.dims4().map_err(|e| self.fail(e))?;
        let (cells, channels) = ((h * w) as u64, c as u64);
        let plan = match (&self.selector, cell_bytes, &self.ladder) {
            (Some(_), Some(b), Some(ladder)) => Some(ladder.plan(b, cells, channels)),
            (Some(s), Some(b), None) => Some(Plan::Values {
                lossy: None,
                selector: s.sized(b),
            }),
            (Some(s), None, _) => Some(Plan::Values {
                lossy: None,
                selector: s.clone(),
            }),
            (None, ..) => None,
        };
        if self.autoencode || plan == Some(Plan::Latent) {
            let codec = m
                .codec
                .as_ref()
                .ok_or_else(|| self.fail("the weights hold no learned codec"))?;
            let latent = codec.encode(level0, false).and_then(|z| z.squeeze(0));
            let t = tensor_bytes(
                "bev_features",
                &latent.map_err(|e| self.fail(e))?,
                vec![CodecId::Autoencoder],
            )
            .map_err(|e| self.fail(e))?;
            let bytes = t.1.len() as u64;
            return Ok((vec![t], plan.map(|_| bytes)));
        }
        let map = level0.squeeze(0).map_err(|e| self.fail(e))?;
        let (lossy, selector) = match plan {
            Some(Plan::Values { lossy, selector }) => (lossy, Some(selector)),
            _ => (None, None),
        };
        match self.values(m, &map, lossy, selector.as_ref())? {
            Ok(made) => Ok(made),
            // Values f16 cannot hold (beyond +/-65504): this frame goes at
            // f32, its cells sized again to the same budget.
            Err(wire::codec::CodecError::F16Range(_)) => {
                let at_f32 = selector.map(|s| s.at(None));
                self.values(m, &map, None, at_f32.as_ref())?.map_err(|e| self.fail(e))
            }
            Err(e) => Err(self.fail(e)),
        }
    }

    /// The map's values (`map`, [C, H, W]): dense, or the cells `selector`
    /// picks, through the sender's own lossy stage `lossy` if any (the
    /// link adds only lossless ones), with their bytes at that stage for a
    /// selecting sender; the inner error is the lossy stage's.
    #[allow(clippy::type_complexity)]
    fn values(
        &self,
        m: &perception::architectures::CoopDetector,
        map: &Tensor,
        lossy: Option<CodecId>,
        selector: Option<&CellSelector>,
    ) -> Result<Result<(Vec<WireTensor>, Option<u64>), wire::codec::CodecError>, EncoderError> {
        let (c, h, w) = map.dims3().map_err(|e| self.fail(e))?;
        let (mut tensors, stage_bytes) = match self.sparse(selector, m, map).map_err(|e| self.fail(e))? {
            Some((sparse, stage_bytes)) => (sparse.to_vec(), Some(stage_bytes)),
            None => (
                vec![tensor_bytes("bev_features", map, vec![]).map_err(|e| self.fail(e))?],
                selector.map(|s| s.dense_bytes((h * w) as u64, c as u64)),
            ),
        };
        if let Some(stage) = lossy {
            let chain = wire::codec::Chain {
                stages: vec![stage],
                zlib_level: 6,
            };
            for (spec, values) in tensors.iter_mut().filter(|(spec, _)| spec.name == "bev_features") {
                let encoded = match chain.encode(values, DType::F32, &spec.shape) {
                    Ok(encoded) => encoded,
                    Err(e) => return Ok(Err(e)),
                };
                (spec.codecs, spec.len) = (vec![stage], encoded.len() as u64);
                *values = encoded;
            }
        }
        Ok(Ok((tensors, stage_bytes)))
    }

    /// The level-0 map `map` ([C, H, W], not autoencoded) as the cells
    /// `selector` picks (`bev_cells` u32 [k], `bev_features` f32 [C, k]:
    /// `wire::sparse`) with their bytes at the lossy stage, or `None` to
    /// send it dense: no selection, or the selection would not be smaller
    /// than the dense map.
    #[allow(clippy::type_complexity)]
    fn sparse(
        &self,
        selector: Option<&CellSelector>,
        m: &perception::architectures::CoopDetector,
        map: &Tensor,
    ) -> candle_core::Result<Option<([(TensorSpec, Vec<u8>); 2], u64)>> {
        let Some(selector) = selector.filter(|_| !self.autoencode) else {
            return Ok(None);
        };
        let (c, h, w) = map.dims3()?;
        let confidence = m.level0_confidence(&map.unsqueeze(0)?)?;
        let cells = selector.cells(&confidence, h, w, c as u64);
        let k = cells.len();
        // Sized at the selector's lossy stage, where the two differ by the indices.
        let stage_bytes = selector.bytes(k as u64, c as u64);
        if stage_bytes >= selector.dense_bytes((h * w) as u64, c as u64) {
            return Ok(None);
        }
        let values = wire::sparse::gather(&map.flatten_all()?.to_vec1::<f32>()?, h * w, &cells);
        let index_bytes: Vec<u8> = cells.iter().flat_map(|i| i.to_le_bytes()).collect();
        let cells_spec = TensorSpec {
            name: "bev_cells".to_string(),
            dtype: DType::U32,
            shape: vec![k as u32],
            codecs: vec![],
            len: index_bytes.len() as u64,
            partial: false,
        };
        Ok(Some((
            [
                (cells_spec, index_bytes),
                f32_tensor("bev_features", &[c as u32, k as u32], &values, vec![]),
            ],
            stage_bytes,
        )))
    }
}

fn f32_tensor(name: &str, shape: &[u32], values: &[f32], codecs: Vec<CodecId>) -> (TensorSpec, Vec<u8>) {
    let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    (
        TensorSpec {
            name: name.to_string(),
            dtype: DType::F32,
            shape: shape.to_vec(),
            codecs,
            len: bytes.len() as u64,
            partial: false,
        },
        bytes,
    )
}

fn tensor_bytes(name: &str, t: &Tensor, codecs: Vec<CodecId>) -> candle_core::Result<(TensorSpec, Vec<u8>)> {
    let shape: Vec<u32> = t.dims().iter().map(|&d| d as u32).collect();
    let values: Vec<f32> = t.flatten_all()?.to_vec1()?;
    Ok(f32_tensor(name, &shape, &values, codecs))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The RSU's encoder of dair_like's ptp with `overrides`.
    fn rsu_encoder(overrides: &[&str]) -> AgentEncoder {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let mut sets = vec![
            "model.detector=ptp".to_string(),
            format!(
                "model.weights=\"{}\"",
                root.join("models/dair_like/ptp.safetensors").display()
            ),
        ];
        sets.extend(overrides.iter().map(|s| s.to_string()));
        let s = sim::scenario::load(&root.join("scenarios/dair_like.toml"), &sets).unwrap();
        let rsu = (0..s.agents.len()).find(|&a| !s.agents[a].ego).unwrap();
        AgentEncoder::load(&s, rsu).unwrap().unwrap()
    }

    #[test]
    fn a_selected_map_leaves_as_cell_indices_and_their_values_and_nothing_else() {
        let select = ["model.select=\"confidence\"", "model.select_fraction=0.015625"];
        let e = rsu_encoder(&[select[0], select[1], "channel.default.codec=[]"]);
        let Model::Coop(m) = &e.model else {
            panic!("ptp is a coop model")
        };
        let (c, h, w) = m.level0_shape();
        let level0 = Tensor::randn(0f32, 1.0, (1, c, h, w), &Device::Cpu).unwrap();
        let (tensors, stage_bytes) = e.bev_tensors(m, &level0, None).unwrap();
        // 1/64 of the cells, rounded up: indices u32 [k], values f32 [C, k].
        let k = (h * w).div_ceil(64);
        let [(cells, index_bytes), (values, value_bytes)] = &tensors[..] else {
            panic!("{tensors:?}")
        };
        assert_eq!(
            (cells.name.as_str(), cells.dtype, &cells.shape[..]),
            ("bev_cells", DType::U32, &[k as u32][..])
        );
        assert_eq!(
            (values.name.as_str(), values.dtype, &values.shape[..]),
            ("bev_features", DType::F32, &[c as u32, k as u32][..])
        );
        assert_eq!((index_bytes.len(), cells.len), (4 * k, 4 * k as u64));
        assert_eq!((value_bytes.len(), values.len), (4 * c * k, (4 * c * k) as u64));
        // Byte count = cells x (index + values).
        assert_eq!(stage_bytes, Some((k * (4 + 4 * c)) as u64));
        // The values are the map's at the listed cells, channel-major.
        let dense = level0.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let idx: Vec<usize> = index_bytes
            .chunks(4)
            .map(|b| u32::from_le_bytes(b.try_into().unwrap()) as usize)
            .collect();
        let got: Vec<f32> = value_bytes
            .chunks(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect();
        for ch in [0, c - 1] {
            for (j, &i) in idx.iter().enumerate() {
                assert_eq!(got[ch * k + j], dense[ch * h * w + i]);
            }
        }
        // Sized at the link's lossy stage, int8: the indices and what the
        // int8 codec makes of the values (a byte each and a scale per channel).
        let (_, at_int8) = rsu_encoder(&select).bev_tensors(m, &level0, None).unwrap();
        let int8 = wire::codec::Chain {
            stages: vec![CodecId::Int8],
            zlib_level: 6,
        }
        .encode(value_bytes, DType::F32, &values.shape)
        .unwrap();
        assert_eq!(int8.len(), k * c + 4 * c);
        assert_eq!(at_int8, Some((4 * k + int8.len()) as u64));
        // Without selection the map leaves dense.
        let (dense_t, none) = rsu_encoder(&[]).bev_tensors(m, &level0, None).unwrap();
        assert_eq!(none, None);
        assert_eq!(dense_t.len(), 1);
        assert_eq!(dense_t[0].1.len(), 4 * c * h * w);
    }
}
