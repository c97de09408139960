//! Detection at the fusion server: turns what actually arrived for a frame
//! (decoded tensors and the pose each message carries, noise included) into
//! the inputs of the scenario's architecture, runs it and scores it against
//! the frame's ground truth, which the server computes itself from the
//! scenario (it never travels over the channel).
//!
//! - `single_lidar` / `early`: the ego's / every sender's points.
//! - `late`: every sender's own boxes, merged in the ego frame.
//! - learned archs: every sender's level-0 map (decoded by the model's
//!   autoencoder when the link used it) and camera features with the
//!   header's calibration, fused as `CoopDetector::forward` does.
//!
//! With `model.fallback = "single_lidar"`, a frame on which no partner's
//! payload arrived in time runs the single-agent weights on the ego's own
//! points instead of early fusion or a learned arch on the ego alone
//! (counted in [`FrameDetector::fallback_frames`]).

use crate::ego_alone_cache::EgoAloneCache;
use crate::received::{FeatureMap, Received};
use crate::report::{DetectionReport, FrameRecord};
use crate::streaming::{DueFrame, ReadyOutput, StreamingReport};
use crate::truth_cache::{EgoTruth, TruthCache};
use candle_core::{Device, Tensor};
use perception::boxes::Detection;
use perception::coop_input::{AgentInput, CameraInput};
use perception::eval::{FrameDetections, eval_gt_of, score};
use perception::sample::{AgentSample, Sample, capture_sample};
use perception::zoo::Model;
use sim::capture::Simulator;
use sim::scenario::{DetectorArch, Scenario};
use std::collections::BTreeMap;
use std::path::PathBuf;

/// Why detection could not start or run.
#[derive(Debug, thiserror::Error)]
pub enum DetectionError {
    #[error("model.weights = {path}: {source}")]
    Weights {
        path: PathBuf,
        #[source]
        source: perception::error::PerceptionError,
    },
    #[error(
        "model.weights = {path}: the file is for the `{found}` profile, the scenario's model.profile is `{expected}`"
    )]
    Profile {
        path: PathBuf,
        found: String,
        expected: &'static str,
    },
    #[error("sender `{sender}`: {message}")]
    Payload { sender: String, message: String },
    #[error("{0}")]
    Model(#[from] candle_core::Error),
    #[error("{0}")]
    Perception(#[from] perception::error::PerceptionError),
}

/// One frame's output: the detections and, when measured, the ego alone's.
#[derive(Debug, Clone)]
struct Detected {
    frame: u64,
    detections: Vec<Detection>,
    alone: Option<Vec<Detection>>,
}

/// A frame's ground truth as the detector is scored on it, and the ego's
/// pose then (both computed from the scenario, never from what travelled).
#[derive(Debug, Clone)]
pub struct FrameTruth {
    pub gt: Vec<perception::boxes::Box3>,
    pub ego_to_world: nalgebra::Isometry3<f64>,
}

/// The server-side detector and its outputs so far.
pub struct FrameDetector {
    arch: DetectorArch,
    model: Model,
    /// Stands in for a cooperative model when no partner arrived.
    fallback: Option<perception::detector::LidarDetector>,
    fallback_frames: usize,
    /// With a fallback: also run the single-agent weights on the ego's own
    /// points on every frame, so a run reports the ego-alone AP on the same
    /// frames (off in realtime, where it would take the server's time).
    measure_ego_alone: bool,
    sim: Simulator,
    seed: u64,
    ego: usize,
    names: Vec<String>,
    outputs: Vec<Detected>,
    /// Where the ground truth of earlier runs of this world is kept.
    truth_cache: Option<TruthCache>,
    /// Entries the truth and ego-alone caches could not store.
    cache_failures: std::cell::RefCell<Vec<String>>,
    /// Frames whose truth was read back from the cache, of all asked for.
    truth_cache_hits: std::cell::Cell<(usize, usize)>,
    /// Where the fallback's ego-alone detections of earlier runs are kept.
    ego_alone_cache: Option<EgoAloneCache>,
    /// Ego-alone detections read back from that cache, of all asked for.
    ego_alone_cache_hits: (usize, usize),
}

fn tensor(f: &FeatureMap) -> candle_core::Result<Tensor> {
    Tensor::from_slice(&f.values, f.dims.as_slice(), &Device::Cpu)
}

impl FrameDetector {
    /// Loads the detector the scenario asks for (`None` when it asks for none).
    /// The weights are the scenario's (`perception::zoo::detector_weights`).
    pub fn new(scenario: &Scenario) -> Result<Option<FrameDetector>, DetectionError> {
        if scenario.model.detector == DetectorArch::None {
            return Ok(None);
        }
        let path = perception::zoo::detector_weights(&scenario.model);
        let model = Model::load(scenario.model.detector, &path).map_err(|source| DetectionError::Weights {
            path: path.clone(),
            source,
        })?;
        let expected = scenario.model.profile.name();
        if model.cfg().profile != expected {
            // Payload sizes (and shared-memory sizing) follow the scenario's profile.
            return Err(DetectionError::Profile {
                path,
                found: model.cfg().profile.clone(),
                expected,
            });
        }
        let fallback = match scenario.model.fallback {
            None => None,
            Some(f) => {
                let path = perception::zoo::fallback_weights(&scenario.model);
                let d = perception::detector::LidarDetector::load(&path, f)
                    .map_err(|source| DetectionError::Weights { path, source })?;
                if d.cfg.grid != model.cfg().grid {
                    return Err(DetectionError::Payload {
                        sender: "model.fallback_weights".into(),
                        message: "the fallback's BEV grid differs from the detector's: both must score the same area"
                            .into(),
                    });
                }
                Some(d)
            }
        };
        Ok(Some(FrameDetector {
            arch: scenario.model.detector,
            model,
            measure_ego_alone: fallback.is_some(),
            fallback,
            fallback_frames: 0,
            sim: Simulator::new(scenario),
            seed: scenario.world.seed,
            ego: scenario.ego_index(),
            names: scenario.agents.iter().map(|a| a.name.clone()).collect(),
            outputs: Vec::new(),
            truth_cache: None,
            cache_failures: Default::default(),
            truth_cache_hits: Default::default(),
            ego_alone_cache: None,
            ego_alone_cache_hits: (0, 0),
        }))
    }

    /// Reads each frame's ground truth from `cache` where an earlier run of
    /// the same world stored it, and stores what it computes there.
    pub fn with_truth_cache(mut self, cache: TruthCache) -> FrameDetector {
        self.truth_cache = Some(cache);
        self
    }

    /// Reads the fallback's detections on the ego's points from `cache`
    /// where an earlier run of the same world stored them for the same
    /// points, and stores what it computes there.
    pub fn with_ego_alone_cache(mut self, cache: EgoAloneCache) -> FrameDetector {
        self.ego_alone_cache = Some(cache);
        self
    }

    /// With an ego-alone cache: detections read back, of all asked for.
    pub fn ego_alone_cache_hits(&self) -> Option<(usize, usize)> {
        self.ego_alone_cache.as_ref().map(|_| self.ego_alone_cache_hits)
    }

    /// The fallback's detections on the ego's own points, through the
    /// ego-alone cache when there is one (`hits` counts what it read back,
    /// `failures` what it could not store).
    fn ego_alone(
        fallback: &perception::detector::LidarDetector,
        cache: Option<&EgoAloneCache>,
        hits: &mut (usize, usize),
        failures: &std::cell::RefCell<Vec<String>>,
        points: &[[f32; 4]],
    ) -> Result<Vec<Detection>, DetectionError> {
        let detect = || Ok::<_, DetectionError>(fallback.detect(&[points])?.remove(0));
        let Some(cache) = cache else {
            return detect();
        };
        let alone = cache.detections(points, detect)?;
        hits.1 += 1;
        hits.0 += usize::from(alone.read_back);
        if let Some(e) = alone.store_failed {
            failures.borrow_mut().push(e.to_string());
        }
        Ok(alone.value)
    }

    /// Stops measuring the ego alone on every frame (a realtime server
    /// spends its time on the scenario's detector only); the fallback still
    /// stands in where no partner arrived.
    pub fn skip_ego_alone(&mut self) {
        self.measure_ego_alone = false;
    }

    fn as_agent(&self, r: &Received) -> AgentSample {
        AgentSample {
            name: self.names[r.sender].clone(),
            is_rsu: false,
            ego: r.sender == self.ego,
            pose: [
                r.pose.0[0],
                r.pose.0[1],
                r.pose.0[2],
                r.pose.rotation().euler_angles().2,
            ],
            points: r.points.clone().unwrap_or_default(),
            has_lidar: r.points.is_some(),
            gt: vec![],
            cameras: vec![],
        }
    }

    /// Whether one sender's decoded message fits this detector, before it is
    /// fused: a sparse map's cells must fit the model's level-0 grid (a
    /// partial delivery can zero some of them, a sender can lie), so that
    /// one bad sender is left out of its frame, not every partner with it.
    pub fn accepts(&self, r: &Received) -> Result<(), String> {
        if let (Model::Coop(m), Some(f)) = (&self.model, &r.bev_features)
            && let Some(cells) = &f.cells
        {
            let (c, h, w) = m.level0_shape();
            let name = self.names.get(r.sender).map_or("an unknown sender", String::as_str);
            if f.dims[0] != c {
                return Err(format!(
                    "{name}: sparse bev_features of {} channels, the model's map has {c}",
                    f.dims[0]
                ));
            }
            wire::sparse::check(f.values.len(), cells, c, h * w)
                .map_err(|e| format!("{name}: sparse bev_features for the model's [{c}, {h}, {w}] map: {e}"))?;
        }
        Ok(())
    }

    /// A learned arch's input of one sender, in the ego frame given by `ego`.
    fn coop_input(
        &self,
        m: &perception::architectures::CoopDetector,
        r: &Received,
        ego: &AgentSample,
    ) -> Result<AgentInput, DetectionError> {
        let sender = || self.names[r.sender].clone();
        let level0 = match &r.bev_features {
            None => None,
            Some(f) => {
                let t = match &f.cells {
                    None => tensor(f)?,
                    Some(cells) => {
                        // Sparse: scattered into the model's level-0 grid, empty elsewhere.
                        let (c, h, w) = m.level0_shape();
                        let refuse = |why: String| DetectionError::Payload {
                            sender: sender(),
                            message: format!(
                                "sparse bev_features {:?} for the model's [{c}, {h}, {w}] map: {why}",
                                f.dims
                            ),
                        };
                        if f.dims[0] != c {
                            return Err(refuse(format!("{} channels", f.dims[0])));
                        }
                        let dense =
                            wire::sparse::scatter(&f.values, cells, c, h * w).map_err(|e| refuse(e.to_string()))?;
                        Tensor::from_vec(dense, (c, h, w), &Device::Cpu)?
                    }
                };
                let t = t.unsqueeze(0)?;
                Some(match (f.autoencoded, &m.codec) {
                    (false, _) => t,
                    (true, Some(codec)) => codec.decode(&t, false)?,
                    (true, None) => {
                        return Err(DetectionError::Payload {
                            sender: sender(),
                            message: "bev_features arrived autoencoded, but the model holds no codec".into(),
                        });
                    }
                })
            }
        };
        let mut cameras = Vec::new();
        if let Some(f) = &r.camera_features {
            let all = tensor(f)?;
            for (k, c) in r.cameras.iter().enumerate() {
                cameras.push(CameraInput {
                    image: None,
                    features: Some(all.narrow(0, k, 1)?),
                    optical_to_agent: c.optical_to_agent.to_isometry(),
                    width: c.width as f64,
                    fx: c.intrinsics[0],
                    cx: c.intrinsics[2],
                    column_labels: None,
                });
            }
        }
        let me = self.as_agent(r);
        Ok(AgentInput {
            name: sender(),
            is_ego: r.sender == self.ego,
            // single_lc runs on the ego's raw points; the others on the maps.
            points: if level0.is_some() { None } else { r.points.clone() },
            level0,
            cameras,
            ego_from_agent: perception::coop::ego_from(ego, &me),
            own_gt: Vec::new(),
            // Received maps were selected by their sender already.
            keep_fraction: None,
            // A stale stand-in's age (`model.max_staleness_ms`); 0 when fresh.
            staleness_s: r.staleness_us as f64 * 1e-6,
        })
    }

    /// Detects on frame `frame` from what arrived and records the output
    /// (scored against the ground truth at report time). Without the ego's
    /// own message (ego down) the frame has no detections.
    pub fn on_frame(&mut self, frame: u64, received: &[Received]) -> Result<(), DetectionError> {
        let ego = received.iter().find(|r| r.sender == self.ego);
        let others = || received.iter().filter(|r| r.sender != self.ego);
        // With a fallback, a frame no partner contributed to runs the single-agent weights.
        let partner_arrived = match &self.model {
            Model::Early(_) => others().any(|r| r.points.is_some()),
            Model::Coop(_) => others().any(|r| r.bev_features.is_some() || r.camera_features.is_some()),
            Model::SingleLidar(_) | Model::Late(_) => true,
        };
        let stand_in = self.fallback.as_ref().filter(|_| !partner_arrived);
        // The ego alone: on every frame a fallback exists for while measured, else where it stands in.
        let alone: Option<Vec<Detection>> = match (&self.fallback, ego) {
            (Some(_), _) if !self.measure_ego_alone && stand_in.is_none() => None,
            (Some(fallback), Some(Received { points: Some(p), .. })) => Some(Self::ego_alone(
                fallback,
                self.ego_alone_cache.as_ref(),
                &mut self.ego_alone_cache_hits,
                &self.cache_failures,
                p,
            )?),
            (Some(_), _) => Some(Vec::new()),
            (None, _) => None,
        };
        let detections: Vec<Detection> = match (ego, &self.model, stand_in) {
            (None, _, _) => Vec::new(),
            (Some(_), _, Some(_)) => {
                self.fallback_frames += 1;
                alone.clone().unwrap_or_default()
            }
            (Some(e), Model::SingleLidar(d), None) => match &e.points {
                Some(p) => d.detect(&[p])?.remove(0),
                None => Vec::new(),
            },
            (Some(e), Model::Early(d), None) => {
                let mut agents = vec![self.as_agent(e)];
                agents.extend(others().filter(|r| r.points.is_some()).map(|r| self.as_agent(r)));
                let s = Sample {
                    seed: self.seed,
                    frame,
                    agents,
                };
                perception::coop::early(d, &s)?
            }
            (Some(e), Model::Late(d), None) => {
                // Stale partner boxes only fill in what the fresh ones lack.
                let ego_s = self.as_agent(e);
                let agents: Vec<(AgentSample, Vec<Detection>, bool)> = std::iter::once(e)
                    .chain(others())
                    .filter_map(|r| r.boxes.clone().map(|b| (self.as_agent(r), b, r.staleness_us > 0)))
                    .collect();
                let of = |stale: bool| -> Vec<(&AgentSample, Vec<Detection>)> {
                    agents
                        .iter()
                        .filter(|a| a.2 == stale)
                        .map(|(a, b, _)| (a, b.clone()))
                        .collect()
                };
                perception::coop::merge_boxes_fresh_first(&d.cfg, &ego_s, &of(false), &of(true))
            }
            (Some(e), Model::Coop(m), None) => {
                let ego_s = self.as_agent(e);
                let mut inputs = vec![self.coop_input(m, e, &ego_s)?];
                for r in others() {
                    inputs.push(self.coop_input(m, r, &ego_s)?);
                }
                match m.check(&inputs) {
                    Ok(()) => m.detect(&[inputs])?.remove(0),
                    // Nothing usable arrived (no LiDAR map at all): no detections for the frame.
                    Err(_) => Vec::new(),
                }
            }
        };
        self.outputs.push(Detected {
            frame,
            detections,
            alone: alone.filter(|_| self.measure_ego_alone),
        });
        Ok(())
    }

    /// The detections of the last frame detected on (tests look at the
    /// output before it is scored).
    #[cfg(test)]
    pub(crate) fn last_detections(&self) -> Option<&[Detection]> {
        self.outputs.last().map(|o| o.detections.as_slice())
    }

    /// Forgets the outputs recorded so far (`v2x fuzz` detects on cases,
    /// not on a run's frames).
    pub fn forget_outputs(&mut self) {
        self.outputs.clear();
    }

    pub fn arch(&self) -> DetectorArch {
        self.arch
    }

    /// Runs the model (and the fallback) once on frame 0 of the scenario
    /// from raw sensor data, so that a realtime run's first frame does not
    /// pay for first use (allocations, the thread pool, sampler caches): a
    /// car's computer is warm before it drives. Nothing is recorded.
    pub fn warm_up(&self) -> Result<(), DetectionError> {
        let sample = capture_sample(&self.sim, 0, self.model.uses_cameras());
        self.model.detect(&sample, &self.model.default_mix())?;
        if let Some(f) = &self.fallback {
            f.detect(&[&sample.agents[self.ego].points])?;
        }
        Ok(())
    }

    /// The ground truth of frame `frame` and the ego's pose: from the truth
    /// cache where it holds the frame, else simulated (and then stored; a
    /// failed store is kept for [`FrameDetector::cache_failures`]).
    pub fn truth(&self, frame: u64) -> FrameTruth {
        let simulate = || {
            let mut sample = capture_sample(&self.sim, frame, false);
            let ego = sample.agents.swap_remove(self.ego);
            EgoTruth {
                frame,
                pose: ego.pose,
                gt: ego.gt,
            }
        };
        let ego = match &self.truth_cache {
            None => simulate(),
            Some(cache) => {
                let got = cache.truth(frame, simulate);
                let (hits, asked) = self.truth_cache_hits.get();
                self.truth_cache_hits
                    .set((hits + usize::from(got.read_back), asked + 1));
                if let Some(e) = got.store_failed {
                    self.cache_failures.borrow_mut().push(e.to_string());
                }
                got.value
            }
        };
        FrameTruth {
            gt: eval_gt_of(&ego.gt, &self.model.cfg().grid),
            ego_to_world: perception::coop::pose_to_world(ego.pose),
        }
    }

    /// Ground-truth and ego-alone cache entries that could not be stored
    /// (the run's results do not depend on them; a later run computes those
    /// entries again).
    pub fn cache_failures(&self) -> Vec<String> {
        self.cache_failures.borrow().clone()
    }

    /// With a truth cache: frames whose truth was read back, of all scored.
    pub fn truth_cache_hits(&self) -> Option<(usize, usize)> {
        self.truth_cache.is_some().then(|| self.truth_cache_hits.get())
    }

    /// The detection report of a run whose assembled frames are `assembled`:
    /// every output scored against its frame's ground truth, the ego alone
    /// where measured, and with `streaming` (realtime) the streaming AP of
    /// every assembled frame, each due `deadline_us` after its capture.
    pub fn report(
        &self,
        assembled: &[FrameRecord],
        deadline_us: u64,
        streaming: bool,
        undecodable: Vec<String>,
    ) -> DetectionReport {
        let truth: BTreeMap<u64, FrameTruth> = assembled.iter().map(|r| (r.frame, self.truth(r.frame))).collect();
        let agent = &self.names[self.ego];
        let scored = |frame: u64, detections: &[Detection]| FrameDetections {
            seed: self.seed,
            frame,
            agent: agent.clone(),
            detections: detections.to_vec(),
            gt: truth.get(&frame).map_or_else(|| self.truth(frame).gt, |t| t.gt.clone()),
        };
        let frames: Vec<FrameDetections> = self.outputs.iter().map(|o| scored(o.frame, &o.detections)).collect();
        let ego_alone_frames: Vec<FrameDetections> = self
            .outputs
            .iter()
            .filter_map(|o| Some(scored(o.frame, o.alone.as_ref()?)))
            .collect();
        let streaming = streaming.then(|| {
            let ready: BTreeMap<u64, u64> = assembled
                .iter()
                .filter_map(|r| Some((r.frame, r.finished_us?)))
                .collect();
            let outputs: Vec<ReadyOutput> = self
                .outputs
                .iter()
                .filter_map(|o| {
                    Some(ReadyOutput {
                        frame: o.frame,
                        ready_us: *ready.get(&o.frame)?,
                        detections: &o.detections,
                    })
                })
                .collect();
            let due: Vec<DueFrame> = assembled
                .iter()
                .map(|r| {
                    let t = &truth[&r.frame];
                    let capture_us = self.sim.scenario().frame_time_us(r.frame);
                    DueFrame {
                        frame: r.frame,
                        capture_us,
                        due_us: capture_us + deadline_us,
                        gt: t.gt.clone(),
                        ego_to_world: t.ego_to_world,
                    }
                })
                .collect();
            let stream = |motion| crate::streaming::stream(&due, &outputs, motion, self.seed, agent);
            StreamingReport::new(
                stream(crate::streaming::Motion::Still),
                Some(&stream(crate::streaming::Motion::Forecast)),
            )
        });
        DetectionReport {
            arch: self.arch,
            ap: score(&frames),
            frames,
            undecodable,
            fallback_frames: self.fallback_frames,
            ego_alone: (self.fallback.is_some() && self.measure_ego_alone).then(|| score(&ego_alone_frames)),
            ego_alone_frames,
            streaming,
        }
    }

    /// Frames on which the fallback detector stood in (no partner arrived).
    pub fn fallback_frames(&self) -> usize {
        self.fallback_frames
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::received::FeatureMap;

    /// The shipped dair_like pyramid_lidar as the fusion server runs it.
    fn pyramid_lidar_detector() -> (sim::Scenario, FrameDetector) {
        let s = sim::scenario::load(
            &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/dair_like.toml"),
            &[
                format!(
                    "model.weights=\"{}/../models/dair_like/pyramid_lidar.safetensors\"",
                    env!("CARGO_MANIFEST_DIR")
                ),
                "model.detector=pyramid_lidar".to_string(),
                "model.fallback=none".to_string(),
            ],
        )
        .unwrap();
        let d = FrameDetector::new(&s).unwrap().unwrap();
        (s, d)
    }

    #[test]
    fn the_truth_cache_gives_the_simulated_truth_and_the_next_run_reads_it() {
        let (s, d) = pyramid_lidar_detector();
        let fresh = d.truth(2);
        assert!(!fresh.gt.is_empty());
        let tmp = tempfile::tempdir().unwrap();
        let cache = || TruthCache::new(sim::cache_dir::CacheDir::open(tmp.path(), &s, 1).unwrap());
        let first = pyramid_lidar_detector().1.with_truth_cache(cache());
        let stored = first.truth(2);
        assert_eq!((&stored.gt, stored.ego_to_world), (&fresh.gt, fresh.ego_to_world));
        assert!(first.cache_failures().is_empty());
        assert_eq!(first.truth_cache_hits(), Some((0, 1)));
        // The next detector of this world reads the entry instead of simulating:
        // an entry moved by 1 m shows in its truth.
        let mut entry = cache().truth(2, || panic!("the first detector stored frame 2")).value;
        entry.pose[0] += 1.0;
        cache().overwrite(&entry).unwrap();
        let next = pyramid_lidar_detector().1.with_truth_cache(cache());
        let read = next.truth(2);
        assert_eq!(next.truth_cache_hits(), Some((1, 1)));
        assert_eq!(read.gt, fresh.gt);
        let moved = read.ego_to_world.translation.x - fresh.ego_to_world.translation.x;
        assert!((moved - 1.0).abs() < 1e-12, "{moved}");
        assert_eq!(d.truth_cache_hits(), None, "no cache");
    }

    #[test]
    fn a_stale_stand_in_reaches_the_model_with_its_age() {
        let (s, d) = pyramid_lidar_detector();
        let Model::Coop(m) = &d.model else {
            panic!("pyramid_lidar is a cooperative model")
        };
        let (c, h, w) = m.level0_shape();
        let received = |staleness_us: u64| Received {
            sender: 1 - s.ego_index(),
            pose: wire::Pose::IDENTITY,
            points: None,
            bev_features: Some(FeatureMap {
                dims: vec![c, h, w],
                values: vec![0.1; c * h * w],
                autoencoded: false,
                cells: None,
            }),
            camera_features: None,
            cameras: vec![],
            boxes: None,
            staleness_us,
        };
        let ego = d.as_agent(&received(0));
        assert_eq!(d.coop_input(m, &received(0), &ego).unwrap().staleness_s, 0.0);
        let stale = d.coop_input(m, &received(200_000), &ego).unwrap();
        assert!((stale.staleness_s - 0.2).abs() < 1e-12, "{}", stale.staleness_s);
    }

    #[test]
    fn a_sparse_map_whose_cells_do_not_fit_the_model_is_refused_by_sender() {
        let (s, d) = pyramid_lidar_detector();
        let Model::Coop(m) = &d.model else {
            panic!("pyramid_lidar is a cooperative model")
        };
        let (c, h, w) = m.level0_shape();
        let partner = 1 - s.ego_index();
        let sparse = |channels: usize, cells: Vec<u32>| Received {
            sender: partner,
            pose: wire::Pose::IDENTITY,
            points: None,
            bev_features: Some(FeatureMap {
                dims: vec![channels, cells.len()],
                values: vec![0.5; channels * cells.len()],
                autoencoded: false,
                cells: Some(cells),
            }),
            camera_features: None,
            cameras: vec![],
            boxes: None,
            staleness_us: 0,
        };
        assert_eq!(d.accepts(&sparse(c, vec![0, 7, (h * w - 1) as u32])), Ok(()));
        // A lost fragment zeroed the tail of the indices: out of order.
        let e = d.accepts(&sparse(c, vec![5, 9, 0, 0])).unwrap_err();
        assert!(
            e.starts_with("rsu: sparse bev_features") && e.contains("cell 0 at position 2"),
            "{e}"
        );
        let e = d.accepts(&sparse(c, vec![(h * w) as u32])).unwrap_err();
        assert!(e.contains("outside"), "{e}");
        let e = d.accepts(&sparse(c + 1, vec![1])).unwrap_err();
        assert!(e.contains(&format!("{} channels", c + 1)), "{e}");
    }
}
