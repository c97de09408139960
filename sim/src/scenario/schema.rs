//! The scenario file's typed schema.
//!
//! A scenario describes one experiment: the world (seed, layout, traffic), the
//! agents with their sensors, and the channel and model settings. Every table
//! rejects unknown keys, so a typo is an error rather than a silently ignored
//! setting. Angles are degrees here (user-facing); the simulator converts them
//! to radians.

use serde::{Deserialize, Serialize};

/// A whole scenario file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// The synthetic world every agent senses.
    pub world: WorldConfig,
    /// Vehicles and roadside units; exactly one is the ego.
    pub agents: Vec<AgentConfig>,
    /// Communication settings: every sender's link to the ego.
    #[serde(default)]
    pub channel: super::channel::ChannelConfig,
    /// What agents share and what the fusion server detects with.
    #[serde(default)]
    pub model: ModelConfig,
    /// Extra compute time per frame, to emulate slower computers.
    #[serde(default, skip_serializing_if = "ComputeConfig::is_default")]
    pub compute: ComputeConfig,
}

/// How the run's processes compute: a fixed delay added to every frame's
/// work, so a run can emulate a computer slower than this one (and a test
/// can make an agent or the fusion server deliberately busy; it matters in
/// realtime runs, where a stage still busy when the next frame is due skips
/// frames; in virtual time it only slows the run down), and the CPU
/// threads of each process.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct ComputeConfig {
    /// Added to every agent's work on each frame it produces (after encoding, before publishing), milliseconds.
    #[serde(default)]
    pub agent_delay_ms: f64,
    /// Added to the fusion server's work on each frame it detects on, milliseconds.
    #[serde(default)]
    pub fusion_delay_ms: f64,
    /// Realtime only: the fusion server stops waiting for partners this
    /// long before a frame is due, so its own work on the frame ends by the
    /// due time, milliseconds (0: wait until the due time). Left out: the
    /// longest of its last 20 frames' compute plus 5 ms (before its
    /// first frame: no partner waited for).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fusion_reserve_ms: Option<f64>,
    /// CPU threads each process of the run computes with (candle's and
    /// rayon's pools). Left out: the machine's cores shared out among the
    /// agents and the fusion server, at least one each; one run's
    /// processes compute at the same time, so threads beyond that only
    /// contend (docs/benchmarks.md, "Threads per process (issue: speed)").
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub threads_per_process: Option<u64>,
}

impl ComputeConfig {
    /// No extra delay anywhere (left out of a written scenario).
    pub fn is_default(&self) -> bool {
        *self == ComputeConfig::default()
    }
}

/// Road layout families.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Layout {
    /// Two crossing two-lane-per-direction roads (DAIR-V2X style).
    Intersection,
    /// One long three-lane-per-direction road.
    Straight,
    /// A 3 x 3 grid of one-lane-per-direction streets with buildings in the blocks.
    GridTown,
}

impl Layout {
    /// Name as written in scenario files.
    pub fn name(self) -> &'static str {
        match self {
            Layout::Intersection => "intersection",
            Layout::Straight => "straight",
            Layout::GridTown => "grid_town",
        }
    }
}

/// The world: deterministic from `seed` and the frame index.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorldConfig {
    /// Seed of every random draw in the world and the sensors.
    pub seed: u64,
    /// Road layout.
    pub layout: Layout,
    /// Moving vehicles per kilometre of lane (0..=120).
    pub traffic_density: f64,
    /// Objects per kilometre of curb, parked vehicles or distractors (0..=150).
    #[serde(default = "default_roadside_density")]
    pub roadside_density: f64,
    /// Share of roadside objects that are distractors (containers, kiosks, hedges)
    /// rather than parked vehicles (0..=1).
    pub distractor_share: f64,
    /// Whether blocks hold buildings (occluders).
    #[serde(default = "default_true")]
    pub buildings: bool,
    /// Frames per second (10 Hz in DAIR-V2X and OPV2V).
    pub frame_rate_hz: f64,
    /// Number of frames in a run.
    pub frames: u64,
}

fn default_roadside_density() -> f64 {
    40.0
}

fn default_true() -> bool {
    true
}

/// Agent kinds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AgentKind {
    /// A connected vehicle driving in a lane.
    Vehicle,
    /// A roadside unit standing on a pole.
    Rsu,
}

/// One agent: where it is, how it moves, what it senses.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentConfig {
    /// Unique name, used in file names, reports and service names.
    pub name: String,
    /// Vehicle or roadside unit.
    pub kind: AgentKind,
    /// Whether this agent is the ego (the receiver that fuses and is evaluated).
    #[serde(default)]
    pub ego: bool,
    /// Vehicles: index of the lane it drives in (see docs/architecture.md for each layout's lanes).
    #[serde(default)]
    pub lane: Option<usize>,
    /// Vehicles: distance along the lane at frame 0, metres.
    #[serde(default)]
    pub start_m: Option<f64>,
    /// Vehicles: constant speed, metres per second; traffic in its lane moves with it.
    #[serde(default)]
    pub speed_mps: Option<f64>,
    /// RSUs: position of the pole on the ground, world metres [x, y].
    #[serde(default)]
    pub position: Option<[f64; 2]>,
    /// RSUs: heading of the unit, degrees counter-clockwise from world +x.
    #[serde(default)]
    pub yaw_deg: Option<f64>,
    /// The LiDAR, if the agent has one.
    #[serde(default)]
    pub lidar: Option<LidarSpec>,
    /// Cameras, in order (up to 8).
    #[serde(default)]
    pub cameras: Vec<CameraSpec>,
}

/// Where a sensor sits on its agent: translation in the agent frame (x forward,
/// y left, z up from the ground) and orientation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct Mount {
    /// Forward offset, metres.
    #[serde(default)]
    pub x: f64,
    /// Leftward offset, metres.
    #[serde(default)]
    pub y: f64,
    /// Height above the ground, metres.
    pub z: f64,
    /// Rotation about the agent's up axis, degrees, counter-clockwise.
    #[serde(default)]
    pub yaw_deg: f64,
    /// Rotation about the sensor's left axis, degrees; positive tilts the sensor down.
    #[serde(default)]
    pub pitch_deg: f64,
    /// Rotation about the sensor's forward axis, degrees.
    #[serde(default)]
    pub roll_deg: f64,
}

/// A spinning (or solid-state, when the horizontal FOV is below 360 deg) LiDAR.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LidarSpec {
    /// Pose on the agent.
    pub mount: Mount,
    /// Number of beams (rows), evenly spaced over the vertical FOV.
    pub beams: u32,
    /// Lowest and highest beam elevation, degrees.
    pub vertical_fov_deg: [f64; 2],
    /// Horizontal field of view, degrees, centred on the sensor's forward axis.
    pub horizontal_fov_deg: f64,
    /// Azimuth steps (columns) over the horizontal FOV.
    pub azimuth_steps: u32,
    /// Maximum range, metres.
    pub max_range_m: f64,
    /// Standard deviation of Gaussian range noise, metres.
    #[serde(default)]
    pub range_noise_m: f64,
    /// Probability that a return is dropped.
    #[serde(default)]
    pub dropout: f64,
}

/// A pinhole camera.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSpec {
    /// Name, unique within the agent (e.g. "front").
    pub name: String,
    /// Pose on the agent.
    pub mount: Mount,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Horizontal field of view, degrees.
    pub hfov_deg: f64,
}

/// Model profiles (design.md section 5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Profile {
    /// Sized to train on a 2-core CPU.
    #[default]
    Cpu,
    /// The paper's shapes.
    Paper,
}

impl Profile {
    /// The name as written in scenario files and weight-file metadata.
    pub fn name(self) -> &'static str {
        match self {
            Profile::Cpu => "cpu",
            Profile::Paper => "paper",
        }
    }
}

/// What an agent puts in its message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PayloadKind {
    /// The raw LiDAR points, agent frame (early fusion).
    RawPoints,
    /// A non-learned LiDAR BEV raster (point counts / max height per cell).
    LidarBev,
    /// The agent's boxes from its own detector, agent frame (late fusion).
    Boxes,
    /// The learned archs' level-0 BEV map from the agent's encoder
    /// (ptp and prgaf: its own cameras painted in), the intermediate-fusion payload.
    BevFeatures,
    /// The camera encoder's features of every camera (coscoco, prgaf, single_lc).
    CameraFeatures,
}

impl PayloadKind {
    /// The name as written in scenario files.
    pub fn name(self) -> &'static str {
        match self {
            PayloadKind::RawPoints => "raw_points",
            PayloadKind::LidarBev => "lidar_bev",
            PayloadKind::Boxes => "boxes",
            PayloadKind::BevFeatures => "bev_features",
            PayloadKind::CameraFeatures => "camera_features",
        }
    }

    /// Whether an agent needs the trained model to produce it.
    pub fn needs_model(self) -> bool {
        matches!(
            self,
            PayloadKind::Boxes | PayloadKind::BevFeatures | PayloadKind::CameraFeatures
        )
    }
}

/// Every architecture of the project, the one type every crate and every
/// `--arch` flag names it by: what the fusion server of `v2x run` detects
/// with (`model.detector`), what `v2x train` / `v2x eval` / `v2x tables`
/// take. Its `name()` is the spelling in scenario files, weight metadata and
/// model file names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
#[value(rename_all = "snake_case")]
pub enum DetectorArch {
    /// No detection: the run reports the ledger and payload contents only.
    #[default]
    #[value(skip)]
    None,
    /// The ego's own points only (no cooperation; the baseline).
    SingleLidar,
    /// Early fusion: every delivered sender's points, moved into the ego
    /// frame with the pose its message carries (noise included), merged.
    Early,
    /// Late fusion: every sender's boxes, moved into the ego frame, merged by NMS.
    Late,
    /// The ego's LiDAR and cameras through RG-Attn, no cooperation.
    SingleLc,
    /// HEAL-style pyramid fusion of the senders' BEV features.
    PyramidLidar,
    /// Paint-To-Puzzle: senders paint their BEV with their cameras, pyramid fusion at the ego.
    Ptp,
    /// Co-Sketching-Co-Coloring: pyramid fusion, then every received camera onto the fused map.
    Coscoco,
    /// Pyramid-RG-Attn Fusion: RG-Attn at every level, then fusion.
    Prgaf,
}

impl DetectorArch {
    /// The name as written in scenario files (and `--arch` of `v2x eval`).
    pub fn name(self) -> &'static str {
        match self {
            DetectorArch::None => "none",
            DetectorArch::SingleLidar => "single_lidar",
            DetectorArch::Early => "early",
            DetectorArch::Late => "late",
            DetectorArch::SingleLc => "single_lc",
            DetectorArch::PyramidLidar => "pyramid_lidar",
            DetectorArch::Ptp => "ptp",
            DetectorArch::Coscoco => "coscoco",
            DetectorArch::Prgaf => "prgaf",
        }
    }

    /// Every architecture that detects, baselines first.
    pub const EVALUABLE: [DetectorArch; 8] = [
        DetectorArch::SingleLidar,
        DetectorArch::Early,
        DetectorArch::Late,
        DetectorArch::SingleLc,
        DetectorArch::PyramidLidar,
        DetectorArch::Ptp,
        DetectorArch::Coscoco,
        DetectorArch::Prgaf,
    ];

    /// The names of every architecture that detects, comma-separated (for messages).
    pub fn known() -> String {
        DetectorArch::EVALUABLE.map(DetectorArch::name).join(", ")
    }

    /// The payloads every agent must share for this detector.
    pub fn needs(self) -> &'static [PayloadKind] {
        match self {
            DetectorArch::None => &[],
            DetectorArch::SingleLidar | DetectorArch::Early => &[PayloadKind::RawPoints],
            DetectorArch::Late => &[PayloadKind::Boxes],
            DetectorArch::SingleLc => &[PayloadKind::RawPoints, PayloadKind::CameraFeatures],
            DetectorArch::PyramidLidar | DetectorArch::Ptp => &[PayloadKind::BevFeatures],
            DetectorArch::Coscoco | DetectorArch::Prgaf => &[PayloadKind::BevFeatures, PayloadKind::CameraFeatures],
        }
    }

    /// Whether agents render their cameras for this detector.
    pub fn uses_cameras(self) -> bool {
        matches!(
            self,
            DetectorArch::SingleLc | DetectorArch::Ptp | DetectorArch::Coscoco | DetectorArch::Prgaf
        )
    }
}

/// Model settings: the detector, its weights and fallback, what agents share.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// Model size profile.
    #[serde(default)]
    pub profile: Profile,
    /// Payloads every agent shares (default: what `detector` needs, or the
    /// LiDAR BEV raster without a detector); see [`ModelConfig::shared`].
    #[serde(default)]
    pub share: Option<Vec<PayloadKind>>,
    /// Detection the fusion server runs and scores (AP) per assembled frame.
    #[serde(default)]
    pub detector: DetectorArch,
    /// Weight file of the detector (default: the shipped weights of the
    /// scenario family, models/<family>/<arch>.safetensors, else models/<arch>.safetensors).
    #[serde(default)]
    pub weights: Option<String>,
    /// What the fusion server detects with on a frame where no partner's
    /// payload arrived in time for a detector trained with partners
    /// (early fusion on its merged-cloud weights, the learned cooperative
    /// archs): only `single_lidar` (the ego's own points, which the ego then
    /// also sends over its local link, never on the air). Without it such a
    /// frame runs that detector on the ego alone, which scores below a
    /// single-agent model.
    /// `"none"` reads as no fallback, so `--set model.fallback=none` turns
    /// off a scenario's fallback.
    #[serde(default, deserialize_with = "no_fallback_is_none")]
    pub fallback: Option<DetectorArch>,
    /// Weight file of the fallback (default: the scenario family's shipped
    /// single_lidar weights).
    #[serde(default)]
    pub fallback_weights: Option<String>,
    /// A partner whose message for a frame did not arrive by its deadline is
    /// fused from its most recent earlier message that had arrived by then,
    /// if that one was captured at most this long before the frame,
    /// milliseconds (0: never; the message's own pose moves it into the
    /// ego's frame). Left out: 0 in virtual time; a realtime run sets it to
    /// two frame periods but for early fusion
    /// ([`ModelConfig::realtime_staleness_ms`]), since a
    /// realtime fusion server stops waiting for partners early enough to
    /// finish by the due time and would otherwise fuse none whose map takes
    /// longer than that.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_staleness_ms: Option<f64>,
    /// Late fusion of stale boxes moves each partner box on to the frame's
    /// capture time with the velocity its object had between the partner's
    /// last two box sets (default: on wherever stale boxes are fused,
    /// `detector = "late"` with `max_staleness_ms` > 0; `false` fuses them
    /// where they were seen).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub box_extrapolation: Option<bool>,
    /// Stale data is moved with the poses of both sides into the ego's
    /// current frame (default, `true`); `false` places it as it lay
    /// relative to the ego when it was captured, as if the ego had not
    /// moved since (the ablation that shows what the compensation buys).
    /// Any detector that fuses partners, with `max_staleness_ms` > 0.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stale_pose_compensation: Option<bool>,
    /// Which of its level-0 cells a sender of BEV features shares: every
    /// one (`"all"`, the default) or the ones its own occupancy confidence
    /// ranks highest (`"confidence"`, sent sparse: cell indices + values),
    /// chosen by exactly one of `select_fraction`, `select_threshold` and
    /// `budget_bytes`.
    #[serde(default, skip_serializing_if = "Select::is_all")]
    pub select: Select,
    /// The share of level-0 cells sent, (0, 1].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub select_fraction: Option<f64>,
    /// Cells whose confidence is at least this, [0, 1].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub select_threshold: Option<f64>,
    /// With `select_threshold`: the confidence map is first smoothed by a
    /// Gaussian of this standard deviation, cells (Where2comm's smoothing).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub select_smoothing_cells: Option<f64>,
    /// As many cells as fit this many bytes per frame for the BEV map
    /// (its indices and values at the link's lossy stage, before the
    /// lossless ones; camera features, which coscoco and prgaf also send,
    /// are not counted), or `"auto"`: each frame sized from the channel's
    /// receiver reports so the whole message arrives by the deadline
    /// (`agent::budget`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub budget_bytes: Option<BudgetBytes>,
    /// With `budget_bytes = "auto"`: the lossy stages the sender may apply
    /// to its map itself, frame by frame (`"f16"`, `"int8"`, and
    /// `"autoencoder"` where `model.weights` hold the learned codec, which
    /// sends the whole map as its latent). Each frame goes in the form that
    /// carries the most cells within the budget, the most precise of equals
    /// (f32, f16, int8, autoencoder: `agent::plan`). The partners' links
    /// then name no lossy stage of their own (their lossless stages still
    /// apply after the sender's). Empty (the default): the link's chain.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub auto_codecs: Vec<super::channel::CodecId>,
    /// With `budget_bytes = "auto"`, for archs whose senders also send
    /// camera features (coscoco, prgaf): a frame goes without them when
    /// they would take more than this share of its budget, its cells taking
    /// those bytes (the receiver then fuses that sender as LiDAR-only where
    /// the features were needed). Unset (the default): always sent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera_share_max: Option<f64>,
}

/// Which level-0 cells a sender shares (`model.select`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Select {
    #[default]
    All,
    Confidence,
}

impl Select {
    pub fn is_all(&self) -> bool {
        *self == Select::All
    }
}

/// A byte budget per frame (`model.budget_bytes`): a number, or `"auto"`,
/// sized from the channel's receiver reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(untagged)]
pub enum BudgetBytes {
    Bytes(u64),
    Auto(AutoBudget),
}

/// A whole number of bytes or the word `"auto"`; anything else is refused
/// with what the key takes (serde's untagged enums say only that no
/// variant matched).
impl<'de> Deserialize<'de> for BudgetBytes {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<BudgetBytes, D::Error> {
        struct Expect;
        impl serde::de::Visitor<'_> for Expect {
            type Value = BudgetBytes;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a whole number of bytes >= 1 or \"auto\"")
            }
            fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<BudgetBytes, E> {
                Ok(BudgetBytes::Bytes(v))
            }
            fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<BudgetBytes, E> {
                u64::try_from(v)
                    .map(BudgetBytes::Bytes)
                    .map_err(|_| E::invalid_value(serde::de::Unexpected::Signed(v), &self))
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<BudgetBytes, E> {
                match v {
                    "auto" => Ok(BudgetBytes::Auto(AutoBudget::Auto)),
                    _ => Err(E::invalid_value(serde::de::Unexpected::Str(v), &self)),
                }
            }
        }
        d.deserialize_any(Expect)
    }
}

impl std::fmt::Display for BudgetBytes {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            BudgetBytes::Bytes(b) => write!(f, "{b}"),
            BudgetBytes::Auto(_) => f.write_str("\"auto\""),
        }
    }
}

/// The word `auto`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AutoBudget {
    Auto,
}

fn no_fallback_is_none<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<DetectorArch>, D::Error> {
    Ok(Option::<DetectorArch>::deserialize(d)?.filter(|a| *a != DetectorArch::None))
}

/// Frame periods of staleness a realtime run fuses where the scenario
/// leaves `model.max_staleness_ms` out: the previous frame's message, with
/// room for one that came later still.
pub const REALTIME_STALENESS_PERIODS: f64 = 2.0;

/// The most `model.max_staleness_ms` may be, milliseconds.
pub const MAX_STALENESS_MS: f64 = 10_000.0;

impl ModelConfig {
    /// `max_staleness_ms` as a run uses it (left out: 0).
    pub fn staleness_ms(&self) -> f64 {
        self.max_staleness_ms.unwrap_or(0.0)
    }

    /// The staleness a realtime run of frames `frame_period_ms` apart uses
    /// where the scenario leaves it out: [`REALTIME_STALENESS_PERIODS`]
    /// frame periods, at most [`MAX_STALENESS_MS`], for the detectors that
    /// make up for the age (late fusion moves stale boxes on with their
    /// velocity, the learned archs trained with delayed partners); none for
    /// early fusion, whose stale raw points put a moving car where it was
    /// and cost more than they give (docs/results.md, "Late data").
    pub fn realtime_staleness_ms(&self, frame_period_ms: f64) -> f64 {
        match self.max_staleness_ms {
            Some(ms) => ms,
            None if self.detector == DetectorArch::Early => 0.0,
            None => (REALTIME_STALENESS_PERIODS * frame_period_ms).min(MAX_STALENESS_MS),
        }
    }

    /// The payloads agents share: `share` as written, else what the detector
    /// needs, else the LiDAR BEV raster.
    pub fn shared(&self) -> Vec<PayloadKind> {
        match (&self.share, self.detector) {
            (Some(s), _) => s.clone(),
            (None, DetectorArch::None) => vec![PayloadKind::LidarBev],
            (None, d) => d.needs().to_vec(),
        }
    }

    /// Senders size their payloads from the channel's receiver reports
    /// (`budget_bytes = "auto"`): the run carries a `report/<i>` stream per agent.
    pub fn budget_is_auto(&self) -> bool {
        matches!(self.budget_bytes, Some(BudgetBytes::Auto(_)))
    }
}

impl Scenario {
    /// The scenario's sections the simulator reads (`[world]` and
    /// `[[agents]]`; never the channel, model or compute settings),
    /// serialised: two scenarios with equal bytes here sense the same frames,
    /// which is what the caches of what the simulator produced key on
    /// (`fusion_server::truth_cache`, `agent::capture_cache`).
    pub fn simulation_inputs(&self) -> Vec<u8> {
        let mut bytes = serde_json::to_vec(&self.world).expect("a scenario serialises");
        bytes.push(0);
        bytes.extend(serde_json::to_vec(&self.agents).expect("a scenario serialises"));
        bytes
    }

    /// The payloads agent `agent` sends: [`ModelConfig::shared`], plus the
    /// raw points of the ego when a fallback detector runs on them.
    pub fn shared_by(&self, agent: usize) -> Vec<PayloadKind> {
        let mut kinds = self.model.shared();
        if self.model.fallback.is_some() && agent == self.ego_index() && !kinds.contains(&PayloadKind::RawPoints) {
            kinds.push(PayloadKind::RawPoints);
        }
        kinds
    }

    /// Index of the ego agent (validation guarantees exactly one).
    pub fn ego_index(&self) -> usize {
        self.agents.iter().position(|a| a.ego).unwrap_or(0)
    }

    /// Index of the agent called `name`.
    pub fn agent_index(&self, name: &str) -> Option<usize> {
        self.agents.iter().position(|a| a.name == name)
    }

    /// Every agent's link to the ego with its defaults and overrides applied.
    pub fn resolved_channel(&self) -> super::channel::ResolvedChannel {
        super::channel::ResolvedChannel {
            links: self.agents.iter().map(|a| self.channel.link_for(&a.name)).collect(),
            shared_medium_mbps: self.channel.shared_medium_mbps,
            medium_schedule: self.channel.schedule.clone(),
            frame_rate_hz: self.world.frame_rate_hz,
            ego: self.ego_index(),
        }
    }

    /// Simulated capture time of `frame`, microseconds since the run started.
    pub fn frame_time_us(&self, frame: u64) -> u64 {
        (frame as f64 * 1e6 / self.world.frame_rate_hz).round() as u64
    }
}
