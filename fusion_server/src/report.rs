//! The run's reports as types: what the fusion server sends the orchestrator
//! at the end ([`FusionReport`]) and the `report.json` a run writes
//! ([`RunReport`]), which `v2x run` prints a summary of and `v2x sweep`
//! reads back. Written through `serde_json::Value`, so keys come out sorted
//! as they always have.

use crate::compute::ComputeBlock;
use crate::streaming::StreamingReport;
use channel_emulator::fate::{Fate, Outcome};
use channel_emulator::ledger::{FateCounts, LatencyStats, LedgerSummary};
use perception::ap::Evaluation;
use perception::eval::FrameDetections;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use wire::auth::RejectionCounts;

/// What one sender contributed to an assembled frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SenderInFrame {
    pub agent: String,
    /// `None` when the message was still travelling at the deadline.
    pub fate: Option<Fate>,
    /// BEV cells with at least one point, after decoding.
    pub bev_cells: Option<u64>,
    /// Points received, after decoding.
    pub points: Option<u64>,
    /// Why a delivered message could not be used (a tensor that does not
    /// decode through its codecs, a shape the detector does not take).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub undecodable: Option<String>,
    /// Its message for this frame did not arrive by the deadline; the one of
    /// this earlier frame stood in (`model.max_staleness_ms`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stale_from_frame: Option<u64>,
    /// How much older than this frame the data that stood in was (its
    /// capture time before this frame's), milliseconds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub staleness_ms: Option<f64>,
    /// How its BEV features came, when its message carried them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bev_map: Option<SharedMap>,
    /// Its message carried camera features (coscoco, prgaf; a sender may
    /// leave them out under `model.camera_share_max`).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub camera_features: bool,
}

/// How a sender's BEV feature map travelled (read from the message's
/// tensor descriptors): which cells and through which codec stages.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SharedMap {
    /// Cells sent: the selected ones (`bev_cells`), else every cell.
    pub cells: u64,
    /// Selected cells (`model.select = "confidence"`) rather than the whole map.
    pub sparse: bool,
    /// The codec stages of `bev_features`, first applied first (the
    /// sender's own lossy stage, if it chose one, then the link's).
    pub codecs: Vec<wire::CodecId>,
}

impl SharedMap {
    /// The map's form in `message`, if it carries BEV features.
    pub fn of(message: &wire::Message) -> Option<SharedMap> {
        let (features, _) = message.tensor("bev_features")?;
        let dims = features.dims();
        let selected = message
            .tensor("bev_cells")
            .map(|(cells, _)| cells.dims().first().copied().unwrap_or(0));
        let cells = match selected {
            Some(k) => k as u64,
            None => dims.iter().skip(1).fold(1u64, |n, &d| n.saturating_mul(d as u64)),
        };
        Some(SharedMap {
            cells,
            sparse: selected.is_some(),
            codecs: features.codec_stages(),
        })
    }

    /// Its lossy stage (`f32` without one) and whether sparse or dense,
    /// e.g. "int8 sparse": how report.json's `shared_maps` counts frames.
    pub fn form(&self) -> String {
        let lossy = self.codecs.first().filter(|c| c.is_lossy()).map_or("f32", |c| c.name());
        format!("{lossy} {}", if self.sparse { "sparse" } else { "dense" })
    }
}

/// One assembled frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameRecord {
    pub frame: u64,
    pub by_deadline: bool,
    pub senders: Vec<SenderInFrame>,
    /// Realtime: why the server did not detect on the frame ("compute
    /// busy": it went on with a newer complete frame; "no data of the ego's
    /// own": the ego agent skipped or lost it, so the last output stands).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub skipped: Option<String>,
    /// Realtime: decoding, fusion and detection of the frame, microseconds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub compute_us: Option<u64>,
    /// Realtime: when the detection output was ready, microseconds of run time.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub finished_us: Option<u64>,
    /// Realtime: when the frame was assembled, microseconds of run time.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub assembled_us: Option<u64>,
    /// Realtime: how long before the frame's deadline the server had stopped
    /// waiting for partners (`compute.fusion_reserve_ms`; absent while the
    /// server did not yet know its own compute time and waited for none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reserve_us: Option<u64>,
}

/// The detector's results at the fusion server.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DetectionReport {
    pub arch: sim::scenario::DetectorArch,
    pub ap: Evaluation,
    /// Every frame's detections and ground truth (written to detections.json).
    pub frames: Vec<FrameDetections>,
    /// Delivered messages the detector could not decode, with the reason.
    pub undecodable: Vec<String>,
    /// Frames on which the single-agent fallback stood in.
    pub fallback_frames: usize,
    /// With a fallback: its AP on the ego's own points over the same frames.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ego_alone: Option<Evaluation>,
    /// With a fallback: its detections on the ego's own points, every frame.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub ego_alone_frames: Vec<FrameDetections>,
    /// Realtime: streaming AP over every assembled frame.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub streaming: Option<StreamingReport>,
}

/// The fusion server's report block, sent to the orchestrator at `finish`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FusionReport {
    pub detection: Option<DetectionReport>,
    pub ledger: LedgerSummary,
    pub frames_assembled: u64,
    pub frames: Vec<FrameRecord>,
    pub outcomes: Vec<Outcome>,
    /// Decoding, fusion and detection per detected frame, microseconds.
    #[serde(default)]
    pub detect_us: Vec<u64>,
    /// Messages on `link` and `fate` that failed authentication.
    #[serde(default)]
    pub rejected: RejectionCounts,
    /// Second fates the channel sent for a (sender, frame), not recorded.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub duplicate_fates: Vec<String>,
}

impl FusionReport {
    /// The report of a run whose fusion server died: its ledger rebuilt
    /// from the fates the channel published, nothing assembled or detected.
    pub fn of_outcomes(outcomes: Vec<Outcome>, names: &[String]) -> FusionReport {
        let mut ledger = channel_emulator::ledger::Ledger::new();
        for o in outcomes {
            // One fate per (sender, frame) by construction; a duplicate would change nothing.
            let _ = ledger.record(o);
        }
        FusionReport {
            detection: None,
            ledger: ledger.summary(names),
            frames_assembled: 0,
            frames: Vec::new(),
            outcomes: ledger.outcomes().cloned().collect(),
            detect_us: Vec::new(),
            rejected: RejectionCounts::default(),
            duplicate_fates: Vec::new(),
        }
    }
}

/// How a run's frames were clocked.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TimeMode {
    /// The orchestrator ticks frames; arrival times are simulated; reproducible.
    Virtual,
    /// Agents are ticked on the wall clock and the emulator holds messages
    /// until their arrival time.
    Realtime,
}

/// The variant of `all` whose `name` is `s`, or a message naming `what`
/// was asked for and the names there are (the settings below parse this
/// way, so each lists its names once, in `name`).
fn parse_by_name<T: Copy>(s: &str, all: &[T], name: fn(T) -> &'static str, what: &str) -> Result<T, String> {
    all.iter().copied().find(|&t| name(t) == s).ok_or_else(|| {
        let names: Vec<&str> = all.iter().map(|&t| name(t)).collect();
        format!("unknown {what} '{s}': expected {}", names.join(" or "))
    })
}

impl TimeMode {
    pub const ALL: [TimeMode; 2] = [TimeMode::Virtual, TimeMode::Realtime];

    pub fn name(self) -> &'static str {
        match self {
            TimeMode::Virtual => "virtual",
            TimeMode::Realtime => "realtime",
        }
    }
}

impl std::str::FromStr for TimeMode {
    type Err = String;

    fn from_str(s: &str) -> Result<TimeMode, String> {
        parse_by_name(s, &TimeMode::ALL, TimeMode::name, "time mode")
    }
}

/// When the agents simulate their sensors. The simulation is this
/// harness's cost, not a car's: a real sensor's data is ready at capture.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SensorTiming {
    /// At each frame's capture, on the run's cores (what every run did
    /// before the choice existed; a virtual-time run waits for it anyway).
    #[default]
    Inline,
    /// Every frame before the clock starts, held in memory (realtime): the
    /// cores then carry only the perception, as a car's computer does.
    Ahead,
}

impl SensorTiming {
    pub const ALL: [SensorTiming; 2] = [SensorTiming::Inline, SensorTiming::Ahead];

    pub fn name(self) -> &'static str {
        match self {
            SensorTiming::Inline => "inline",
            SensorTiming::Ahead => "ahead",
        }
    }
}

impl std::str::FromStr for SensorTiming {
    type Err = String;

    fn from_str(s: &str) -> Result<SensorTiming, String> {
        parse_by_name(s, &SensorTiming::ALL, SensorTiming::name, "sensor timing")
    }
}

/// Fates of the run: the total's counts, their sum, and each link's counts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LedgerBlock {
    #[serde(flatten)]
    pub counts: FateCounts,
    /// Every fate recorded.
    pub total: u64,
    /// Keyed by sender name.
    pub per_link: BTreeMap<String, FateCounts>,
}

/// Bytes on the air, in total, per link and per ticked frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BytesOnAir {
    pub total: u64,
    pub per_link: BTreeMap<String, u64>,
    pub per_frame: f64,
    pub mbit_per_frame: f64,
    /// 0 when nothing went on the air.
    pub log2_bytes_per_frame: f64,
    /// Bytes sent over the span from the first transmission start to the
    /// last transmission end, megabits per second.
    pub throughput_mbps: f64,
}

/// Latency of arrived messages, milliseconds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LatencyBlock {
    pub p50: f64,
    pub p95: f64,
    pub max: f64,
    pub per_link: BTreeMap<String, LatencyStats>,
}

/// The detector's scores in report.json (its frames go to detections.json).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DetectionSummary {
    pub arch: sim::scenario::DetectorArch,
    pub ap: Evaluation,
    pub undecodable: Vec<String>,
    pub fallback_frames: usize,
    /// With a fallback: its AP on the ego's own points over the same frames.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ego_alone: Option<Evaluation>,
    /// Frames the detector ran on (`ap` scores these).
    #[serde(default)]
    pub frames_detected: usize,
    /// Realtime: streaming AP over every assembled frame (`ap` scores only
    /// the frames detected on, each against its own output).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub streaming: Option<StreamingReport>,
}

/// An agent that went down during the run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentDown {
    pub agent: String,
    pub from_frame: u64,
    /// Always "sender down".
    pub reason: String,
    /// Its exit status as the orchestrator saw it.
    pub status: String,
}

/// Versions of the code and the wire format that produced a report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Versions {
    pub v2x: String,
    pub wire: u16,
}

/// `report.json` of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunReport {
    /// Frames the orchestrator ticked.
    pub frames: u64,
    pub transport: String,
    pub time_mode: TimeMode,
    pub ledger: LedgerBlock,
    pub bytes_on_air: BytesOnAir,
    pub latency_ms: LatencyBlock,
    pub frames_assembled: u64,
    pub detection: Option<DetectionSummary>,
    pub agents_down: Vec<AgentDown>,
    pub interrupted: bool,
    /// Realtime: compute time per stage and the stage that limits the frame
    /// rate. (A virtual-time run writes it to run.json instead: wall-clock
    /// measurements would make its report irreproducible.)
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub compute: Option<ComputeBlock>,
    /// How messages were authenticated, and every one that failed.
    #[serde(default)]
    pub security: SecurityBlock,
    /// Per link, the frames on which its earlier message stood in for a
    /// missing one (`model.max_staleness_ms`; per frame in frames.json).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub stale_stand_ins: BTreeMap<String, u64>,
    /// Per partner link, the frames whose BEV map was delivered in each
    /// form ([`SharedMap::form`], e.g. "int8 sparse"; per frame, late
    /// arrivals too, in frames.json's `bev_map`).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub shared_maps: BTreeMap<String, BTreeMap<String, u64>>,
    /// Second fates for a (sender, frame) the fusion server left out (none
    /// in a sound run).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub duplicate_fates: Vec<String>,
    /// Why the run stopped early, if it did.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<ErrorBlock>,
    /// With link or medium schedules: per segment between their steps, the
    /// partner messages on time and the AP (`crate::segments`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub segments: Vec<crate::segments::SegmentBlock>,
    /// The resolved scenario the run used.
    pub scenario: sim::Scenario,
    pub versions: Versions,
}

/// What the orchestrator adds to the fusion server's report.
#[derive(Debug, Clone, PartialEq)]
pub struct RunFacts {
    pub frames_ticked: u64,
    pub transport: String,
    pub time_mode: TimeMode,
    pub agents_down: Vec<AgentDown>,
    pub interrupted: bool,
    pub scenario: sim::Scenario,
    /// Where the run's compute time went ([`ComputeBlock::of_run`]).
    pub compute: ComputeBlock,
    /// Agent messages the channel rejected.
    pub channel_rejected: RejectionCounts,
    /// The process that stopped the run early, if one did.
    pub error: Option<ErrorBlock>,
    /// Who can reach the transport (`SecurityBlock::transport_access`).
    pub transport_access: String,
}

/// report.json's `error` block: the run stopped early because a process
/// died, failed or fell silent; the report covers the frames run until then.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ErrorBlock {
    pub process: String,
    pub message: String,
}

/// report.json's `security` block: every message of the run carries a MAC
/// under its stream's key (`wire::auth`); a message that fails (bad MAC,
/// replay, wrong sender for its topic, malformed) is counted here by
/// stream and reason. Its sender and frame are only claims, so it has no
/// ledger entry: a forger cannot touch a genuine message's fate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SecurityBlock {
    /// How messages are authenticated.
    pub mac: String,
    /// Who can reach the transport at all.
    #[serde(default)]
    pub transport_access: String,
    /// Every rejected message, channel and fusion server together.
    pub rejected: RejectionCounts,
}

impl Default for SecurityBlock {
    fn default() -> SecurityBlock {
        SecurityBlock {
            mac: MAC_SCHEME.to_string(),
            transport_access: String::new(),
            rejected: RejectionCounts::default(),
        }
    }
}

/// What `SecurityBlock::mac` says.
pub const MAC_SCHEME: &str = "keyed BLAKE3 (128-bit tag) per stream, replay window of 64";

impl RunReport {
    /// The run's report from the fusion server's block and the orchestrator's facts.
    pub fn new(fusion: &FusionReport, facts: RunFacts) -> RunReport {
        let ledger = &fusion.ledger;
        let total = &ledger.total;
        let frames = facts.frames_ticked.max(1) as f64;
        let per_frame = total.bytes_on_air as f64 / frames;
        let sent: Vec<(u64, u64, u64)> = fusion
            .outcomes
            .iter()
            .filter_map(|o| Some((o.tx_start_us?, o.tx_end_us?, o.bytes_on_air)))
            .collect();
        let throughput_mbps = match (sent.iter().map(|s| s.0).min(), sent.iter().map(|s| s.1).max()) {
            (Some(a), Some(b)) if b > a => sent.iter().map(|s| s.2).sum::<u64>() as f64 * 8.0 / (b - a) as f64,
            _ => 0.0,
        };
        RunReport {
            frames: facts.frames_ticked,
            transport: facts.transport,
            time_mode: facts.time_mode,
            ledger: LedgerBlock {
                counts: total.ledger,
                total: total.ledger.total(),
                per_link: ledger.per_link.iter().map(|(k, v)| (k.clone(), v.ledger)).collect(),
            },
            bytes_on_air: BytesOnAir {
                total: total.bytes_on_air,
                per_link: ledger
                    .per_link
                    .iter()
                    .map(|(k, v)| (k.clone(), v.bytes_on_air))
                    .collect(),
                per_frame,
                mbit_per_frame: per_frame * 8.0 / 1e6,
                log2_bytes_per_frame: if per_frame > 0.0 { per_frame.log2() } else { 0.0 },
                throughput_mbps,
            },
            latency_ms: LatencyBlock {
                p50: total.latency.p50_ms,
                p95: total.latency.p95_ms,
                max: total.latency.max_ms,
                per_link: ledger.per_link.iter().map(|(k, v)| (k.clone(), v.latency)).collect(),
            },
            frames_assembled: fusion.frames_assembled,
            detection: fusion.detection.as_ref().map(|d| DetectionSummary {
                arch: d.arch,
                ap: d.ap.clone(),
                undecodable: d.undecodable.clone(),
                fallback_frames: d.fallback_frames,
                ego_alone: d.ego_alone.clone(),
                frames_detected: d.frames.len(),
                streaming: d.streaming.clone(),
            }),
            compute: (facts.time_mode == TimeMode::Realtime).then_some(facts.compute),
            error: facts.error.clone(),
            duplicate_fates: fusion.duplicate_fates.clone(),
            stale_stand_ins: {
                let mut counts = BTreeMap::new();
                for s in fusion.frames.iter().flat_map(|f| &f.senders) {
                    if s.stale_from_frame.is_some() {
                        *counts.entry(s.agent.clone()).or_insert(0) += 1;
                    }
                }
                counts
            },
            shared_maps: {
                let ego = &facts.scenario.agents[facts.scenario.ego_index()].name;
                let mut counts: BTreeMap<String, BTreeMap<String, u64>> = BTreeMap::new();
                let partners = fusion
                    .frames
                    .iter()
                    .flat_map(|f| &f.senders)
                    .filter(|s| s.agent != *ego);
                for s in partners.filter(|s| s.fate == Some(Fate::Delivered)) {
                    if let Some(map) = &s.bev_map {
                        *counts
                            .entry(s.agent.clone())
                            .or_default()
                            .entry(map.form())
                            .or_insert(0) += 1;
                    }
                }
                counts
            },
            security: {
                let mut rejected = facts.channel_rejected.clone();
                rejected.merge(&fusion.rejected);
                SecurityBlock {
                    mac: MAC_SCHEME.to_string(),
                    transport_access: facts.transport_access.clone(),
                    rejected,
                }
            },
            agents_down: facts.agents_down,
            interrupted: facts.interrupted,
            segments: crate::segments::segments(
                &crate::segments::boundaries(&facts.scenario),
                facts.frames_ticked,
                facts.scenario.ego_index(),
                &fusion.outcomes,
                fusion.detection.as_ref(),
            ),
            scenario: facts.scenario,
            versions: Versions {
                v2x: env!("CARGO_PKG_VERSION").to_string(),
                wire: wire::VERSION,
            },
        }
    }

    /// The ego agent's name.
    pub fn ego_name(&self) -> &str {
        &self.scenario.agents[self.scenario.ego_index()].name
    }

    /// Reads a report.json, naming the file when it cannot.
    pub fn read(path: &std::path::Path) -> Result<RunReport, String> {
        let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
        serde_json::from_slice(&bytes).map_err(|e| format!("{}: not a run report: {e}", path.display()))
    }
}

/// Pretty JSON with sorted keys (through `serde_json::Value`, whose maps are
/// ordered), as every report of this project is written.
pub fn to_sorted_json<T: Serialize>(v: &T) -> serde_json::Result<Vec<u8>> {
    serde_json::to_vec_pretty(&serde_json::to_value(v)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_shared_maps_form_comes_from_its_tensor_descriptors() {
        use wire::{CodecId, DType, Header, Message, Pose, TensorSpec};
        let spec = |name: &str, dtype, shape: &[u32], codecs: Vec<CodecId>, len| TensorSpec {
            name: name.into(),
            dtype,
            shape: shape.to_vec(),
            codecs,
            len,
            partial: false,
        };
        let build = |tensors: &[(TensorSpec, &[u8])]| {
            Message::build(Header::new(1, 1, 0, 0, Pose::IDENTITY), 0, tensors).unwrap()
        };
        // 3 of a map's cells, 2 channels, int8 at the sender then lz4 on the link.
        let cells = [0u8; 12];
        let values = wire::codec::Chain {
            stages: vec![CodecId::Int8, CodecId::Lz4],
            zlib_level: 6,
        }
        .encode(&[0u8; 24], DType::F32, &[2, 3])
        .unwrap();
        let sparse = build(&[
            (spec("bev_cells", DType::U32, &[3], vec![], 12), &cells),
            (
                spec(
                    "bev_features",
                    DType::F32,
                    &[2, 3],
                    vec![CodecId::Int8, CodecId::Lz4],
                    values.len() as u64,
                ),
                &values,
            ),
        ]);
        let map = SharedMap::of(&sparse).unwrap();
        assert_eq!((map.cells, map.sparse, map.form().as_str()), (3, true, "int8 sparse"));
        let dense = build(&[(spec("bev_features", DType::F32, &[2, 4, 5], vec![], 160), &[0u8; 160])]);
        let map = SharedMap::of(&dense).unwrap();
        assert_eq!((map.cells, map.sparse, map.form().as_str()), (20, false, "f32 dense"));
        let points = build(&[(spec("points", DType::F32, &[1, 4], vec![], 16), &[0u8; 16])]);
        assert_eq!(SharedMap::of(&points), None);
    }

    #[test]
    fn time_modes_parse_by_name() {
        assert_eq!("virtual".parse(), Ok(TimeMode::Virtual));
        assert_eq!("realtime".parse::<TimeMode>().map(TimeMode::name), Ok("realtime"));
        assert_eq!(
            "wall".parse::<TimeMode>(),
            Err("unknown time mode 'wall': expected virtual or realtime".to_string())
        );
        for t in SensorTiming::ALL {
            assert_eq!(t.name().parse(), Ok(t));
        }
        assert_eq!(
            "later".parse::<SensorTiming>(),
            Err("unknown sensor timing 'later': expected inline or ahead".to_string())
        );
    }

    #[test]
    fn the_run_report_sums_the_ledger_and_measures_throughput() {
        let mut a = Outcome::unsent(0, 1, 0, Fate::Delivered, "", 0, 0);
        (a.reason, a.bytes_on_air, a.tx_start_us, a.tx_end_us) = (None, 1_000, Some(0), Some(1_000));
        let mut b = a.clone();
        (b.frame, b.tx_start_us, b.tx_end_us) = (1, Some(3_000), Some(4_000));
        let mut ledger = channel_emulator::ledger::Ledger::new();
        ledger.record(a.clone()).unwrap();
        ledger.record(b.clone()).unwrap();
        let names = vec!["ego".to_string(), "rsu".to_string()];
        let fusion = FusionReport {
            detection: None,
            ledger: ledger.summary(&names),
            frames_assembled: 2,
            frames: Vec::new(),
            outcomes: vec![a, b],
            detect_us: Vec::new(),
            rejected: RejectionCounts::default(),
            duplicate_fates: Vec::new(),
        };
        let r = RunReport::new(
            &fusion,
            RunFacts {
                frames_ticked: 2,
                transport: "iceoryx2".into(),
                time_mode: TimeMode::Virtual,
                agents_down: Vec::new(),
                interrupted: false,
                compute: ComputeBlock::default(),
                channel_rejected: RejectionCounts::default(),
                error: None,
                transport_access: String::new(),
                scenario: sim::scenario::load(
                    &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/dair_like.toml"),
                    &[],
                )
                .unwrap(),
            },
        );
        assert_eq!((r.ledger.counts.delivered, r.ledger.total), (2, 2));
        assert_eq!(r.ledger.per_link["rsu"].delivered, 2);
        assert_eq!((r.bytes_on_air.total, r.bytes_on_air.per_frame), (2_000, 1_000.0));
        // 16 000 bits over 4 000 us.
        assert_eq!(r.bytes_on_air.throughput_mbps, 4.0);
        assert_eq!(r.bytes_on_air.log2_bytes_per_frame, 1_000f64.log2());
        let json = to_sorted_json(&r).unwrap();
        let back: RunReport = serde_json::from_slice(&json).unwrap();
        assert_eq!(back, r);
        let text = String::from_utf8(json).unwrap();
        assert!(
            text.find("\"bytes_on_air\"").unwrap() < text.find("\"detection\"").unwrap(),
            "keys sorted"
        );
        assert_eq!(back.ego_name(), "vehicle");
    }
}
