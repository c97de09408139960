//! Where a run's time went, apart from the link: each agent's sensor
//! simulation and encoding, the fusion server's decoding, fusion and
//! detection, and each link's time on the air, per frame (p50 / p95 / max),
//! with the stage whose per-frame time bounds the frame rate. In realtime a
//! stage slower than the frame period skips frames (fate "skipped").

use crate::report::{FrameRecord, SensorTiming};
use channel_emulator::fate::Outcome;
use channel_emulator::ledger::nearest_rank;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Per-frame times of one stage, milliseconds (nearest-rank percentiles; all
/// 0 without samples).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct TimeSpread {
    pub count: u64,
    pub p50_ms: f64,
    pub p95_ms: f64,
    pub max_ms: f64,
}

impl TimeSpread {
    /// The spread of `samples`, microseconds.
    pub fn of_us(samples: &[u64]) -> TimeSpread {
        let mut s = samples.to_vec();
        s.sort_unstable();
        if s.is_empty() {
            return TimeSpread::default();
        }
        let ms = |us: u64| us as f64 / 1e3;
        TimeSpread {
            count: s.len() as u64,
            p50_ms: ms(nearest_rank(&s, 0.50)),
            p95_ms: ms(nearest_rank(&s, 0.95)),
            max_ms: ms(*s.last().expect("not empty")),
        }
    }
}

/// What one agent reported per frame it produced (the orchestrator collects it).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct AgentTimes {
    /// Sensor simulation per frame (this harness's cost, not a car's; with
    /// the sensors simulated ahead, taking the frame from memory).
    pub capture_us: Vec<u64>,
    /// Payload and model work per frame, the compute delay included.
    pub encode_us: Vec<u64>,
    /// Frames it skipped while busy.
    pub skipped: u64,
}

/// One agent's compute.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentCompute {
    pub capture: TimeSpread,
    pub encode: TimeSpread,
    /// Capture and encode together: how long the agent was busy per frame.
    pub busy: TimeSpread,
    pub skipped: u64,
}

/// The fusion server's compute: decoding, fusion and detection per frame,
/// the frames it skipped because it was busy and, in realtime, how early it
/// stopped waiting for partners to finish by each frame's due time.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct FusionCompute {
    pub detect: TimeSpread,
    pub skipped: u64,
    /// Realtime, with a detector that waits for partners: the time each
    /// detected frame's deadline reserved for the server's own work, i.e.
    /// partners were waited for until that long before the deadline at
    /// most (`compute.fusion_reserve_ms`; partners the server did not
    /// expect by then were not waited for at all; frames before it knew
    /// its own compute time, when it waited for none, are not counted).
    #[serde(default)]
    pub reserve: TimeSpread,
    /// Realtime: partner messages that met their deadline but arrived after
    /// the server had stopped waiting for their frame, so they were fused
    /// only as stale data for a later frame (`model.max_staleness_ms`), if
    /// at all.
    #[serde(default)]
    pub partners_after_cutoff: u64,
}

/// A link's time, apart from compute: transmission (first bit to last on
/// the air, what bounds the link's frame rate) and submission to arrival
/// (queueing, transmission and propagation).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LinkTime {
    pub on_air: TimeSpread,
    pub submit_to_arrival: TimeSpread,
}

/// The stage with the longest median per-frame time.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct LimitingStage {
    /// "agent <name>", "link <name>" or "fusion".
    pub stage: String,
    pub p50_ms: f64,
    /// Whether that time exceeds the frame period, so the stage cannot keep
    /// up with the frame rate (in realtime it skips frames).
    pub limits_frame_rate: bool,
}

/// report.json's `compute` block (all zero in a report written before it existed).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct ComputeBlock {
    pub frame_period_ms: f64,
    /// When the agents simulated their sensors: with `ahead` (before the
    /// clock started) an agent's `capture` is only the time to take the
    /// frame from memory, and its `busy` time is the perception's alone.
    #[serde(default)]
    pub sensors: SensorTiming,
    pub agents: BTreeMap<String, AgentCompute>,
    pub fusion: FusionCompute,
    /// Links that carried messages over the air (not the ego's own).
    pub links: BTreeMap<String, LinkTime>,
    pub limiting_stage: LimitingStage,
}

impl ComputeBlock {
    /// The block of a run of `scenario` whose agents simulated their
    /// sensors `sensors`: the agents' reports (scenario order) and the
    /// fusion server's.
    pub fn of_run(
        scenario: &sim::Scenario,
        sensors: SensorTiming,
        agents: &[AgentTimes],
        fusion: &crate::report::FusionReport,
    ) -> ComputeBlock {
        let names: Vec<String> = scenario.agents.iter().map(|a| a.name.clone()).collect();
        ComputeBlock {
            sensors,
            ..ComputeBlock::new(
                1e3 / scenario.world.frame_rate_hz,
                &names,
                agents,
                &fusion.detect_us,
                &fusion.frames,
                &fusion.outcomes,
            )
        }
    }

    /// The block from the agents' reports (`agents[i]` is agent `names[i]`),
    /// the fusion server's time per detected frame, its frames and the
    /// ledger's outcomes.
    pub fn new(
        frame_period_ms: f64,
        names: &[String],
        agents: &[AgentTimes],
        detect_us: &[u64],
        frames: &[FrameRecord],
        outcomes: &[Outcome],
    ) -> ComputeBlock {
        let mut stages: Vec<(String, f64)> = Vec::new();
        let mut agent_block = BTreeMap::new();
        for (name, t) in names.iter().zip(agents) {
            let busy: Vec<u64> = t.capture_us.iter().zip(&t.encode_us).map(|(c, e)| c + e).collect();
            let a = AgentCompute {
                capture: TimeSpread::of_us(&t.capture_us),
                encode: TimeSpread::of_us(&t.encode_us),
                busy: TimeSpread::of_us(&busy),
                skipped: t.skipped,
            };
            if a.busy.count > 0 {
                stages.push((format!("agent {name}"), a.busy.p50_ms));
            }
            agent_block.insert(name.clone(), a);
        }
        let mut links = BTreeMap::new();
        for (i, name) in names.iter().enumerate() {
            let mine = || outcomes.iter().filter(move |o| o.sender == i);
            let on_air: Vec<u64> = mine()
                .filter_map(|o| Some(o.tx_end_us?.saturating_sub(o.tx_start_us?)))
                .collect();
            if on_air.is_empty() {
                continue;
            }
            let arrival: Vec<u64> = mine()
                .filter_map(|o| Some(o.arrival_time_us?.saturating_sub(o.submit_time_us)))
                .collect();
            let l = LinkTime {
                on_air: TimeSpread::of_us(&on_air),
                submit_to_arrival: TimeSpread::of_us(&arrival),
            };
            stages.push((format!("link {name}"), l.on_air.p50_ms));
            links.insert(name.clone(), l);
        }
        let delivered: std::collections::BTreeSet<(usize, u64)> = outcomes
            .iter()
            .filter(|o| o.fate == channel_emulator::fate::Fate::Delivered)
            .map(|o| (o.sender, o.frame))
            .collect();
        let detected = || frames.iter().filter(|f| f.skipped.is_none());
        // A detected frame always has the ego's own fate: a sender without
        // one at assembly is a partner the server stopped waiting for.
        let after_cutoff = detected()
            .filter(|f| f.reserve_us.is_some())
            .flat_map(|f| {
                f.senders
                    .iter()
                    .enumerate()
                    .filter(|(s, sender)| sender.fate.is_none() && delivered.contains(&(*s, f.frame)))
            })
            .count();
        let reserves: Vec<u64> = detected().filter_map(|f| f.reserve_us).collect();
        let fusion = FusionCompute {
            detect: TimeSpread::of_us(detect_us),
            skipped: frames
                .iter()
                .filter(|f| f.skipped.as_deref() == Some(channel_emulator::fate::COMPUTE_BUSY))
                .count() as u64,
            reserve: TimeSpread::of_us(&reserves),
            partners_after_cutoff: after_cutoff as u64,
        };
        if fusion.detect.count > 0 {
            stages.push(("fusion".into(), fusion.detect.p50_ms));
        }
        // The first of equals, in the order agents, links, fusion.
        let limiting_stage = stages
            .iter()
            .fold(None::<&(String, f64)>, |best, s| match best {
                Some(b) if b.1 >= s.1 => Some(b),
                _ => Some(s),
            })
            .map_or(
                LimitingStage {
                    stage: "none".into(),
                    p50_ms: 0.0,
                    limits_frame_rate: false,
                },
                |(stage, p50)| LimitingStage {
                    stage: stage.clone(),
                    p50_ms: *p50,
                    limits_frame_rate: *p50 > frame_period_ms,
                },
            );
        ComputeBlock {
            frame_period_ms,
            sensors: SensorTiming::Inline,
            agents: agent_block,
            fusion,
            links,
            limiting_stage,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use channel_emulator::fate::Fate;

    #[test]
    fn spreads_are_nearest_rank_milliseconds() {
        let s = TimeSpread::of_us(&(1..=20).map(|k| k * 1_000).collect::<Vec<_>>());
        assert_eq!((s.count, s.p50_ms, s.p95_ms, s.max_ms), (20, 10.0, 19.0, 20.0));
        assert_eq!(TimeSpread::of_us(&[]), TimeSpread::default());
    }

    #[test]
    fn the_slowest_median_stage_limits_and_only_past_the_period() {
        let names = vec!["car".to_string(), "rsu".to_string()];
        let agents = vec![
            AgentTimes {
                capture_us: vec![10_000; 3],
                encode_us: vec![5_000; 3],
                skipped: 0,
            },
            AgentTimes {
                capture_us: vec![20_000; 3],
                encode_us: vec![130_000, 140_000, 150_000],
                skipped: 2,
            },
        ];
        let mut sent = Outcome::unsent(0, 1, 0, Fate::Delivered, "", 0, 160_000);
        (sent.tx_start_us, sent.tx_end_us, sent.arrival_time_us) = (Some(160_000), Some(190_000), Some(200_000));
        let frame = |f: u64, skipped: Option<&str>| FrameRecord {
            frame: f,
            by_deadline: false,
            senders: vec![],
            skipped: skipped.map(str::to_string),
            compute_us: None,
            finished_us: None,
            assembled_us: None,
            reserve_us: None,
        };
        let frames = vec![
            frame(0, None),
            frame(1, Some("compute busy")),
            frame(2, None),
            frame(3, Some("no data of the ego's own")),
        ];
        let detect = [60_000, 80_000];
        let c = ComputeBlock::new(100.0, &names, &agents, &detect, &frames, &[sent]);
        assert_eq!(c.agents["rsu"].busy.p50_ms, 160.0);
        assert_eq!(c.agents["rsu"].skipped, 2);
        assert_eq!(c.links["rsu"].on_air.p50_ms, 30.0);
        assert_eq!(c.links["rsu"].submit_to_arrival.max_ms, 40.0);
        assert!(
            !c.links.contains_key("car"),
            "the ego's own link carries nothing on the air"
        );
        assert_eq!(
            (c.fusion.detect.count, c.fusion.detect.p50_ms, c.fusion.skipped),
            (2, 60.0, 1)
        );
        assert_eq!(
            c.limiting_stage,
            LimitingStage {
                stage: "agent rsu".into(),
                p50_ms: 160.0,
                limits_frame_rate: true
            }
        );
        let fast = ComputeBlock::new(200.0, &names, &agents, &detect, &frames, &[]);
        assert!(!fast.limiting_stage.limits_frame_rate, "160 ms fits a 200 ms period");
        let none = ComputeBlock::new(100.0, &names, &[], &[], &[], &[]);
        assert_eq!(none.limiting_stage.stage, "none");
    }

    #[test]
    fn partners_delivered_after_the_cutoff_are_counted() {
        let names = vec!["car".to_string(), "rsu".to_string()];
        let sender = |fate: Option<Fate>| crate::report::SenderInFrame {
            agent: String::new(),
            fate,
            bev_cells: None,
            points: None,
            undecodable: None,
            stale_from_frame: None,
            staleness_ms: None,
            bev_map: None,
            camera_features: false,
        };
        let frame = |f: u64, rsu: Option<Fate>, reserve_us: Option<u64>| FrameRecord {
            frame: f,
            by_deadline: rsu.is_none(),
            senders: vec![sender(Some(Fate::Delivered)), sender(rsu)],
            skipped: None,
            compute_us: Some(30_000),
            finished_us: None,
            assembled_us: None,
            reserve_us,
        };
        // Frame 0: no reserve yet (waited for no partner); 1: the RSU's map
        // came after the cutoff but by its deadline; 2: it came in time;
        // 3: after the cutoff and late (not counted: it missed its deadline anyway).
        let frames = vec![
            frame(0, None, None),
            frame(1, None, Some(40_000)),
            frame(2, Some(Fate::Delivered), Some(45_000)),
            frame(3, None, Some(50_000)),
        ];
        let fate = |f: u64, fate: Fate| Outcome::unsent(0, 1, f, fate, "", f * 100_000, 0);
        let outcomes = vec![
            fate(0, Fate::Delivered),
            fate(1, Fate::Delivered),
            fate(2, Fate::Delivered),
            fate(3, Fate::Late),
        ];
        let c = ComputeBlock::new(100.0, &names, &[], &[30_000; 4], &frames, &outcomes);
        assert_eq!(c.fusion.partners_after_cutoff, 1);
        assert_eq!(
            (c.fusion.reserve.count, c.fusion.reserve.p50_ms, c.fusion.reserve.max_ms),
            (3, 45.0, 50.0)
        );
    }
}
