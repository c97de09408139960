//! What a cooperative model is given for one frame: every agent's points and
//! camera images with the transform that brings its frame into the ego's,
//! built from a [`Sample`] under a per-agent sensor mix (L, C, LC), with the
//! training augmentation applied consistently to all agents.

use crate::augment::Augment;
use crate::boxes::Box3;
use crate::camera::image_tensor;
use crate::config::CameraSpec;
use crate::coop::ego_from;
use crate::error::{PerceptionError, Result};
use crate::sample::{CameraRecord, Sample};
use candle_core::{Device, Tensor};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

/// The sensors an agent contributes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Modality {
    pub lidar: bool,
    pub camera: bool,
}

impl Modality {
    pub const L: Modality = Modality {
        lidar: true,
        camera: false,
    };
    pub const C: Modality = Modality {
        lidar: false,
        camera: true,
    };
    pub const LC: Modality = Modality {
        lidar: true,
        camera: true,
    };
    pub const NONE: Modality = Modality {
        lidar: false,
        camera: false,
    };

    /// `L`, `C`, `LC` (or `-` for an agent that takes no part).
    pub fn parse(text: &str) -> Option<Modality> {
        match text.trim().to_ascii_uppercase().as_str() {
            "L" => Some(Modality::L),
            "C" => Some(Modality::C),
            "LC" | "CL" => Some(Modality::LC),
            "-" | "NONE" => Some(Modality::NONE),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match (self.lidar, self.camera) {
            (true, true) => "LC",
            (true, false) => "L",
            (false, true) => "C",
            (false, false) => "-",
        }
    }
}

/// A sensor mix in the paper's notation: the ego's modality, then (after
/// `+`) the modality every other agent has, e.g. `LC+L`; a lone `LC` means
/// the ego alone.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SensorMix {
    pub ego: Modality,
    /// None: the other agents do not take part.
    pub others: Option<Modality>,
}

impl SensorMix {
    /// Every agent with everything it carries.
    pub const FULL: SensorMix = SensorMix {
        ego: Modality::LC,
        others: Some(Modality::LC),
    };

    pub fn parse(text: &str) -> Option<SensorMix> {
        let mut parts = text.split('+');
        let ego = Modality::parse(parts.next()?)?;
        let others = match parts.next() {
            Some(o) => Some(Modality::parse(o)?),
            None => None,
        };
        if parts.next().is_some() {
            return None;
        }
        Some(SensorMix { ego, others })
    }

    pub fn name(&self) -> String {
        match self.others {
            Some(o) => format!("{}+{}", self.ego.name(), o.name()),
            None => self.ego.name().to_string(),
        }
    }

    /// Modality of agent `i` of a sample (the mix limited to what it carries).
    pub fn of(&self, s: &Sample, i: usize) -> Modality {
        let want = if i == s.ego() {
            self.ego
        } else {
            self.others.unwrap_or(Modality::NONE)
        };
        let a = &s.agents[i];
        Modality {
            lidar: want.lidar && a.has_lidar,
            camera: want.camera && !a.cameras.is_empty(),
        }
    }
}

/// One camera, ready for the encoder and RG-Attn.
#[derive(Debug, Clone)]
pub struct CameraInput {
    /// [3, image_h, image_w]; None when `features` came over the channel.
    pub image: Option<Tensor>,
    /// F_cam [1, C2, H2, W2] as received (the sender ran the camera encoder).
    pub features: Option<Tensor>,
    pub optical_to_agent: Isometry3<f64>,
    pub width: f64,
    pub fx: f64,
    pub cx: f64,
    /// Per-column labels for the auxiliary head (training).
    pub column_labels: Option<Vec<u32>>,
}

/// One agent's contribution to a frame.
#[derive(Debug, Clone)]
pub struct AgentInput {
    pub name: String,
    pub is_ego: bool,
    /// Agent-frame points when its LiDAR takes part.
    pub points: Option<Vec<[f32; 4]>>,
    /// The agent's level-0 map [1, C0, H, W] as received over the channel
    /// (learned archs; the receiver then needs no points).
    pub level0: Option<Tensor>,
    pub cameras: Vec<CameraInput>,
    /// Agent frame -> ego frame (possibly with pose noise).
    pub ego_from_agent: Isometry3<f64>,
    /// The agent's own GT boxes (agent frame) its LiDAR hit: occupancy targets.
    pub own_gt: Vec<Box3>,
    /// A partner's level-0 map computed here from raw inputs crosses the
    /// channel as its most confident cells, this share of them, the rest
    /// empty (confidence-selected sparse sharing, as `model.select`
    /// sends it; training with random shares). `None`: every cell.
    pub keep_fraction: Option<f64>,
    /// How old the agent's data is when fused, seconds: 0 for data of the
    /// ego's frame, more for a stale message standing in
    /// (`model.max_staleness_ms`) or a delayed partner in training. A
    /// delay-aware fusion weighs the agent less by it.
    pub staleness_s: f64,
}

/// A camera record's pose as an isometry.
pub fn optical_pose(c: &CameraRecord) -> Isometry3<f64> {
    c.optical_to_agent.to_isometry()
}

/// The rigid transform a relative pose becomes when both frames get the
/// same augmentation `p -> A p` (A: flip, rotation, scale): A T A^-1, which
/// is rigid for planar poses.
pub fn conjugate(aug: &Augment, t: &Isometry3<f64>) -> Isometry3<f64> {
    let yaw = t.rotation.euler_angles().2;
    let yaw = if aug.flip { -yaw } else { yaw };
    let v = t.translation.vector;
    let b = aug.bbox(&Box3 {
        x: v.x,
        y: v.y,
        z: v.z,
        l: 1.0,
        w: 1.0,
        h: 1.0,
        yaw: 0.0,
    });
    Isometry3::from_parts(
        Translation3::new(b.x, b.y, b.z),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
    )
}

/// How to turn a sample into model inputs.
#[derive(Debug, Clone, Copy)]
pub struct InputSpec<'a> {
    pub mix: SensorMix,
    pub augment: Augment,
    pub camera: &'a CameraSpec,
    /// Keep per-column labels (training).
    pub labels: bool,
}

/// The inputs of every agent taking part (the ego always first), and the
/// ego-frame GT boxes after augmentation (all records; callers filter).
pub fn agent_inputs(s: &Sample, spec: &InputSpec, dev: &Device) -> Result<Vec<AgentInput>> {
    let ego_i = s.ego();
    let ego = &s.agents[ego_i];
    let mut order: Vec<usize> = vec![ego_i];
    order.extend((0..s.agents.len()).filter(|&i| i != ego_i));
    let aug = spec.augment;
    let mut out = Vec::new();
    for i in order {
        let m = spec.mix.of(s, i);
        if !m.lidar && !m.camera {
            continue;
        }
        let a = &s.agents[i];
        let t = ego_from(ego, a);
        let points = m.lidar.then(|| {
            let mut p = a.points.clone();
            aug.points(&mut p);
            p
        });
        let mut cameras = Vec::new();
        if m.camera {
            for c in &a.cameras {
                cameras.push(camera_input(
                    &a.name,
                    c,
                    spec.camera,
                    dev,
                    &aug,
                    spec.labels,
                    "the sample holds no image (build the dataset with --images)",
                )?);
            }
        }
        let own_gt =
            a.gt.iter()
                .filter(|g| g.own_points > 0)
                .map(|g| aug.bbox(&g.bbox))
                .collect();
        out.push(AgentInput {
            name: a.name.clone(),
            is_ego: i == ego_i,
            points,
            level0: None,
            cameras,
            ego_from_agent: conjugate(&aug, &t),
            own_gt,
            keep_fraction: None,
            staleness_s: 0.0,
        });
    }
    Ok(out)
}

/// One camera record as a model input: its image tensor, its extrinsic
/// (augmented with `aug`) and, with `labels`, its per-column labels. A
/// record without a picture is an error naming the agent, the camera and
/// `missing` (why it has none).
fn camera_input(
    agent: &str,
    c: &CameraRecord,
    camera: &CameraSpec,
    dev: &Device,
    aug: &Augment,
    labels: bool,
    missing: &str,
) -> Result<CameraInput> {
    // The camera as the augmented scene sees it (a flip mirrors its picture).
    let c = &aug.camera(c);
    let Some(image) = image_tensor(c, camera, dev)? else {
        return Err(PerceptionError::Config(format!(
            "agent `{agent}` camera `{}`: {missing}",
            c.name
        )));
    };
    Ok(CameraInput {
        image: Some(image),
        features: None,
        optical_to_agent: optical_pose(c),
        width: c.width as f64,
        fx: c.fx,
        cx: c.cx,
        column_labels: if labels {
            crate::camera::column_targets(c, camera.w2)
        } else {
            None
        },
    })
}

/// One agent's own view of a capture, as its process has it (agent frame,
/// no augmentation, no labels): what it encodes before the channel. The
/// cameras are included when `cameras` and they were rendered.
pub fn agent_input_from_capture(
    c: &sim::capture::AgentCapture,
    name: &str,
    is_ego: bool,
    cameras: bool,
    camera: &CameraSpec,
    dev: &Device,
) -> Result<AgentInput> {
    let mut inputs = Vec::new();
    if cameras {
        for k in &c.cameras {
            let rec = crate::sample::camera_record(k, None);
            inputs.push(camera_input(
                name,
                &rec,
                camera,
                dev,
                &Augment::IDENTITY,
                false,
                "the capture rendered no image",
            )?);
        }
    }
    Ok(AgentInput {
        name: name.to_string(),
        is_ego,
        points: c.lidar.as_ref().map(crate::sample::points_in_agent_frame),
        level0: None,
        cameras: inputs,
        ego_from_agent: Isometry3::identity(),
        own_gt: Vec::new(),
        keep_fraction: None,
        staleness_s: 0.0,
    })
}

/// Inference inputs: no augmentation, no column labels.
pub fn inference_inputs(s: &Sample, mix: &SensorMix, camera: &CameraSpec, dev: &Device) -> Result<Vec<AgentInput>> {
    agent_inputs(
        s,
        &InputSpec {
            mix: *mix,
            augment: Augment::IDENTITY,
            camera,
            labels: false,
        },
        dev,
    )
}

/// The sample as a receiver with pose error sees it: `offsets[i]` (x m,
/// y m, yaw rad; the channel emulator's draw) added to every non-ego
/// agent's world pose, the ego's own pose kept. Sensor data are unchanged,
/// so each agent's data lands where its wrong pose says.
pub fn apply_pose_noise(s: &mut Sample, offsets: &[[f64; 3]]) {
    let ego = s.ego();
    for (i, a) in s.agents.iter_mut().enumerate() {
        if i == ego {
            continue;
        }
        if let Some(&[dx, dy, dyaw]) = offsets.get(i) {
            a.pose[0] += dx;
            a.pose[1] += dy;
            a.pose[3] = sim::frames::wrap_angle(a.pose[3] + dyaw);
        }
    }
}

/// Drops every partner point outside that partner's own BEV grid (its own
/// frame), the ego's points kept. A partner's feature map and its own
/// detections cover only that grid, while its raw points reach as far as its
/// LiDAR does; cropping gives early fusion the coverage of intermediate and
/// late fusion (the diagnostic behind `v2x eval --crop-partners`).
pub fn crop_partner_points(s: &mut Sample, grid: &crate::config::GridSpec) {
    let ego = s.ego();
    for (i, a) in s.agents.iter_mut().enumerate() {
        if i != ego {
            a.points.retain(|p| grid.contains(p[0] as f64, p[1] as f64));
        }
    }
}

/// Keeps the ego and at most `max - 1` partners drawn at random (order
/// kept): training on large fleets at the cost of small ones. Pyramid
/// fusion's softmax over agents makes a model trained this way run on any
/// agent count; the GT rule then counts only the kept agents' LiDAR hits.
pub fn keep_agents(s: &mut Sample, max: usize, rng: &mut impl rand::Rng) {
    let max = max.max(1);
    if s.agents.len() <= max {
        return;
    }
    let ego = s.ego();
    let mut partners: Vec<usize> = (0..s.agents.len()).filter(|&i| i != ego).collect();
    // Partial Fisher-Yates: the first max - 1 entries are a uniform draw.
    for k in 0..max - 1 {
        let j = rng.random_range(k..partners.len());
        partners.swap(k, j);
    }
    let mut keep = vec![false; s.agents.len()];
    keep[ego] = true;
    for &i in &partners[..max - 1] {
        keep[i] = true;
    }
    let mut i = 0;
    s.agents.retain(|_| {
        i += 1;
        keep[i - 1]
    });
}

/// Ego-frame training boxes of a cooperative model: vehicles in the grid
/// that some taking-part LiDAR hit, plus (`with_cameras`) those the
/// scenario's evaluation rule keeps; augmented like the inputs.
pub fn coop_train_gt(s: &Sample, mix: &SensorMix, with_cameras: bool, aug: &Augment) -> Vec<Box3> {
    let ego = &s.agents[s.ego()];
    let mut hit: std::collections::BTreeSet<u32> = std::collections::BTreeSet::new();
    for (i, a) in s.agents.iter().enumerate() {
        if mix.of(s, i).lidar {
            hit.extend(a.gt.iter().filter(|g| g.own_points > 0).map(|g| g.id));
        }
    }
    ego.gt
        .iter()
        .filter(|g| hit.contains(&g.id) || (with_cameras && g.evaluable))
        .map(|g| aug.bbox(&g.bbox))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sample::fixtures::{agent, gt};
    use nalgebra::Point3;

    #[test]
    fn mixes_parse_and_name() {
        let m = SensorMix::parse("LC+C").unwrap();
        assert_eq!(m.ego, Modality::LC);
        assert_eq!(m.others, Some(Modality::C));
        assert_eq!(m.name(), "LC+C");
        assert_eq!(SensorMix::parse("l").unwrap().others, None);
        assert!(SensorMix::parse("LX").is_none());
        assert!(SensorMix::parse("L+L+L").is_none());
    }

    #[test]
    fn crop_keeps_partner_points_inside_their_own_grid_only() {
        let grid = crate::config::ModelConfig::cpu().grid;
        let far = [80.0, 0.0, 0.0, 0.0];
        let mut s = Sample {
            seed: 1,
            frame: 0,
            agents: vec![
                agent("ego", true, [0.0; 4], vec![]),
                agent("rsu", false, [30.0, 0.0, 0.0, 0.0], vec![]),
            ],
        };
        for a in &mut s.agents {
            a.points.push(far);
        }
        crop_partner_points(&mut s, &grid);
        assert_eq!(s.agents[0].points, vec![[1.0, 0.0, 0.0, 0.0], far]);
        assert_eq!(s.agents[1].points, vec![[1.0, 0.0, 0.0, 0.0]]);
    }

    #[test]
    fn keep_agents_keeps_the_ego_and_draws_partners_uniformly() {
        use rand::SeedableRng;
        let names = ["a", "b", "ego", "c", "d"];
        let s = Sample {
            seed: 1,
            frame: 0,
            agents: names.iter().map(|n| agent(n, *n == "ego", [0.0; 4], vec![])).collect(),
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut counts = std::collections::BTreeMap::new();
        for _ in 0..4000 {
            let mut k = s.clone();
            keep_agents(&mut k, 3, &mut rng);
            let kept: Vec<&str> = k.agents.iter().map(|a| a.name.as_str()).collect();
            assert_eq!(kept.len(), 3);
            assert!(kept.contains(&"ego"));
            // Order kept, so the ego index still comes from the ego flag.
            let pos: Vec<usize> = kept
                .iter()
                .map(|n| names.iter().position(|m| m == n).unwrap())
                .collect();
            assert!(pos.windows(2).all(|w| w[0] < w[1]), "{kept:?}");
            for n in kept.into_iter().filter(|n| *n != "ego") {
                *counts.entry(n.to_string()).or_insert(0usize) += 1;
            }
        }
        // Each of 4 partners is kept with probability 2/4: 2000 of 4000.
        for (n, c) in &counts {
            assert!((c.abs_diff(2000)) < 150, "{n}: {c}");
        }
        let mut small = s.clone();
        small.agents.truncate(2);
        let before = small.clone();
        keep_agents(&mut small, 3, &mut rng);
        assert_eq!(small, before, "fewer agents than the cap: untouched");
        let mut one = s.clone();
        keep_agents(&mut one, 1, &mut rng);
        assert_eq!(one.agents.len(), 1);
        assert!(one.agents[0].ego);
    }

    #[test]
    fn pose_noise_moves_only_the_partners_and_training_gt_follows_the_mix() {
        let s = Sample {
            seed: 1,
            frame: 0,
            agents: vec![
                // Box 1: the ego's LiDAR hit it; box 2: only the RSU's; box 3: only a camera saw it.
                agent(
                    "ego",
                    true,
                    [0.0, 0.0, 0.0, 0.0],
                    vec![gt(1, 5.0, 9, true), gt(2, 20.0, 0, true), gt(3, 30.0, 0, true)],
                ),
                agent("rsu", false, [10.0, 0.0, 0.0, 0.0], vec![gt(2, 10.0, 40, true)]),
            ],
        };
        let mut noisy = s.clone();
        apply_pose_noise(&mut noisy, &[[5.0, 5.0, 1.0], [0.5, -0.25, 0.01]]);
        assert_eq!(noisy.agents[0].pose, s.agents[0].pose, "the ego keeps its own pose");
        assert!((noisy.agents[1].pose[0] - 10.5).abs() < 1e-12 && (noisy.agents[1].pose[1] + 0.25).abs() < 1e-12);
        assert!((noisy.agents[1].pose[3] - 0.01).abs() < 1e-12);
        let ids = |v: Vec<Box3>| v.iter().map(|b| b.x as u32).collect::<Vec<_>>();
        let l_l = SensorMix::parse("L+L").unwrap();
        let l = SensorMix::parse("L").unwrap();
        assert_eq!(ids(coop_train_gt(&s, &l_l, false, &Augment::IDENTITY)), vec![5, 20]);
        assert_eq!(ids(coop_train_gt(&s, &l, false, &Augment::IDENTITY)), vec![5]);
        assert_eq!(ids(coop_train_gt(&s, &l, true, &Augment::IDENTITY)), vec![5, 20, 30]);
        // Inputs: ego first, own GT only where its LiDAR hit, transform ego <- rsu.
        let spec = InputSpec {
            mix: l_l,
            augment: Augment::IDENTITY,
            camera: &crate::config::ModelConfig::tiny().camera,
            labels: false,
        };
        let inputs = agent_inputs(&s, &spec, &Device::Cpu).unwrap();
        assert_eq!(inputs.len(), 2);
        assert!(inputs[0].is_ego && inputs[0].own_gt.len() == 1);
        assert!((inputs[1].ego_from_agent.translation.vector.x - 10.0).abs() < 1e-12);
        // A mix without partners leaves the RSU out.
        let alone = agent_inputs(&s, &InputSpec { mix: l, ..spec }, &Device::Cpu).unwrap();
        assert_eq!(alone.len(), 1);
    }

    #[test]
    fn conjugated_pose_maps_augmented_points_like_the_augmented_scene() {
        let t = Isometry3::from_parts(
            Translation3::new(12.0, -4.0, 0.5),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.7),
        );
        for aug in [
            Augment {
                flip: true,
                rotation: 0.4,
                scale: 1.04,
            },
            Augment {
                flip: false,
                rotation: -1.1,
                scale: 0.97,
            },
        ] {
            let c = conjugate(&aug, &t);
            let p = [3.0f32, 1.5, 0.8, 0.0];
            // Augment in the agent's frame, then move with the conjugate ...
            let mut pa = [p];
            aug.points(&mut pa);
            let lhs = c * Point3::new(pa[0][0] as f64, pa[0][1] as f64, pa[0][2] as f64);
            // ... equals: move into the ego frame, then augment there.
            let q = t * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            let mut pe = [[q.x as f32, q.y as f32, q.z as f32, 0.0]];
            aug.points(&mut pe);
            assert!((lhs.x - pe[0][0] as f64).abs() < 1e-4, "{aug:?}");
            assert!((lhs.y - pe[0][1] as f64).abs() < 1e-4, "{aug:?}");
            assert!((lhs.z - pe[0][2] as f64).abs() < 1e-4, "{aug:?}");
        }
    }
}
