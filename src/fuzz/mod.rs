//! `v2x fuzz`: hostile messages ([`hostile`]) through the path a message
//! takes in a run, in one process: the channel's authentication
//! (`wire::auth::Verifier`), the emulator (validate, codec chain of the
//! link, pose noise, link model, partial delivery), the fate's way to the
//! fusion server (`Outcome::to_message` and back), the fusion server's
//! structural check and decoding (`fusion_server::received::decode`, with
//! the run's tensor limit), and every `detect_every`-th decoded message
//! the detector itself. Four scenario variants take turns so every
//! receiving path is hit: ptp (learned maps and camera features over an
//! int8 + lz4 link), early fusion (points, zlib), late fusion (boxes) and
//! single_lidar (points, lossy link with partial delivery).
//!
//! A panic anywhere is caught, counted and reported with its case; the
//! command fails if there was one.

pub mod hostile;

use anyhow::{Context, Result};
use channel_emulator::emulator::Emulator;
use channel_emulator::fate::Outcome;
use fusion_server::detection::FrameDetector;
use hostile::{Hostile, TrueShapes};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::Path;
use wire::auth::{RunSecret, Sealer, Stream, Verifier};

/// The run id every case claims.
const RUN_ID: u64 = 0xF022;
/// Cases a variant's emulator takes before it is made afresh (its
/// duplicate-fate book would otherwise grow with the cases).
const EMULATOR_EPOCH: u64 = 500;

/// The scenario variants the cases go through, as `--set` overrides of dair_like.
const VARIANTS: [(&str, &[&str]); 4] = [
    (
        "ptp",
        &[
            "model.detector=ptp",
            "model.fallback=none",
            r#"channel.default.codec=["int8", "lz4"]"#,
        ],
    ),
    (
        "early",
        &[
            "model.detector=early",
            "model.fallback=none",
            r#"channel.default.codec=["zlib"]"#,
        ],
    ),
    (
        "late",
        &["model.detector=late", "model.fallback=none", "channel.default.codec=[]"],
    ),
    (
        "single_lidar",
        &[
            "model.detector=single_lidar",
            "model.fallback=none",
            r#"channel.default.codec=["lz4"]"#,
            r#"channel.default.loss={ kind = "bernoulli", p = 0.01 }"#,
            "channel.default.partial_delivery=true",
        ],
    ),
];

/// What the cases came to.
#[derive(Debug, Default, Serialize)]
pub struct FuzzReport {
    pub cases: u64,
    pub seconds: f64,
    pub cases_per_second: f64,
    pub panics: u64,
    /// The first panics: case number, kind, message.
    pub panic_examples: Vec<String>,
    /// Where each case ended, by kind: "rejected: bad mac", "emulator:
    /// rejected", "undecodable", "decoded", "detected", ...
    pub verdicts: BTreeMap<String, BTreeMap<String, u64>>,
    /// The emulator's outputs that the fusion server's structural check
    /// refused (there must be none: the emulator only sends what validates).
    pub invalid_emulator_outputs: u64,
    pub peak_rss_bytes: u64,
}

struct Variant {
    scenario: sim::Scenario,
    emulator: Emulator,
    /// The channel's clock, microseconds: a frame period per case.
    now_us: f64,
    detector: Option<FrameDetector>,
    tensor_limit: u64,
}

impl Variant {
    fn load(scenario_file: &Path, sets: &[&str]) -> Result<Variant> {
        let scenario = crate::commands::run::resolved_scenario(
            scenario_file,
            &sets.iter().map(|s| s.to_string()).collect::<Vec<_>>(),
        )?;
        let detector = FrameDetector::new(&scenario).context("loading the variant's detector")?;
        let tensor_limit = (0..scenario.agents.len())
            .map(|a| agent::sizing::max_payload_bytes(&scenario, a) as u64)
            .max()
            .unwrap_or(0);
        Ok(Variant {
            emulator: Emulator::new(&scenario.resolved_channel(), scenario.world.seed, RUN_ID),
            now_us: 0.0,
            scenario,
            detector,
            tensor_limit,
        })
    }
}

fn shapes_of(scenario: &sim::Scenario) -> TrueShapes {
    let cfg =
        perception::config::ModelConfig::by_name(scenario.model.profile.name()).expect("every profile has a config");
    let g = perception::warp::BevGeometry::of(&cfg.grid, perception::config::cumulative_strides(&cfg.levels)[0]);
    TrueShapes {
        bev_features: [cfg.levels[0].channels as u32, g.height as u32, g.width as u32],
        camera: [cfg.camera.c2 as u32, cfg.camera.h2 as u32, cfg.camera.w2 as u32],
    }
}

/// Runs `cases` hostile cases from `seed` through the receiving path of
/// `scenario_file`'s variants; the detector runs on every
/// `detect_every`-th decoded message (0: never).
pub fn run(scenario_file: &Path, cases: u64, seed: u64, detect_every: u64) -> Result<FuzzReport> {
    let mut variants = VARIANTS
        .iter()
        .map(|(_, sets)| Variant::load(scenario_file, sets))
        .collect::<Result<Vec<_>>>()?;
    let agents = variants[0].scenario.agents.len() as u32;
    let secret = RunSecret::from_bytes([0x42; 32]);
    let mut sealers: Vec<Sealer> = (0..agents)
        .map(|a| Sealer::new(secret.stream_key(RUN_ID, Stream::Agent(a))))
        .collect();
    let mut verifiers: Vec<Verifier> = (0..agents)
        .map(|a| Verifier::new(Stream::Agent(a), secret.stream_key(RUN_ID, Stream::Agent(a)), RUN_ID))
        .collect();
    let wrong_key = RunSecret::from_bytes([0x43; 32]).stream_key(RUN_ID, Stream::Agent(0));
    let mut hostile = Hostile::new(seed, RUN_ID, agents, shapes_of(&variants[0].scenario));
    let mut report = FuzzReport::default();
    let mut decoded = 0u64;
    // A panic is caught and counted; its default message would flood stderr.
    let previous_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    let started = std::time::Instant::now();
    for n in 0..cases {
        let case = hostile.case(&mut sealers, &wrong_key);
        let kind = case.kind;
        let count = variants.len() as u64;
        let v = &mut variants[(n % count) as usize];
        if n % (EMULATOR_EPOCH * VARIANTS.len() as u64) < VARIANTS.len() as u64 {
            v.emulator = Emulator::new(&v.scenario.resolved_channel(), v.scenario.world.seed, RUN_ID);
            v.now_us = 0.0;
        }
        let verifier = &mut verifiers[case.stream_agent as usize];
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            one_case(
                case,
                verifier,
                v,
                &mut decoded,
                detect_every,
                &mut report.invalid_emulator_outputs,
            )
        }));
        let verdicts = report.verdicts.entry(kind.name().to_string()).or_default();
        match outcome {
            Ok(verdict) => *verdicts.entry(verdict).or_default() += 1,
            Err(payload) => {
                report.panics += 1;
                *verdicts.entry("PANIC".into()).or_default() += 1;
                if report.panic_examples.len() < 10 {
                    let message = payload
                        .downcast_ref::<String>()
                        .cloned()
                        .or_else(|| payload.downcast_ref::<&str>().map(|s| s.to_string()))
                        .unwrap_or_default();
                    report
                        .panic_examples
                        .push(format!("case {n} ({}, seed {seed}): {message}", kind.name()));
                }
            }
        }
    }
    std::panic::set_hook(previous_hook);
    report.cases = cases;
    report.seconds = started.elapsed().as_secs_f64();
    report.cases_per_second = cases as f64 / report.seconds.max(1e-9);
    report.peak_rss_bytes = crate::processes::host::peak_rss_bytes();
    Ok(report)
}

/// One case from the channel's receive to the detector; returns where it ended.
fn one_case(
    case: hostile::Case,
    verifier: &mut Verifier,
    v: &mut Variant,
    decoded: &mut u64,
    detect_every: u64,
    invalid: &mut u64,
) -> String {
    if let Err(why) = verifier.authenticate(&case.header, &case.payload) {
        return format!("rejected: {}", why.reason());
    }
    v.now_us += 1e6 / v.scenario.world.frame_rate_hz;
    if !v
        .emulator
        .offer(v.now_us, &case.header, case.payload, v.scenario.agents.len())
    {
        return "duplicate (sender, frame)".into();
    }
    v.emulator.drain();
    let mut verdict = String::from("emulator: no output");
    while let Some(out) = v.emulator.poll() {
        // The fate's trip to the fusion server.
        let fate = out.outcome.to_message(RUN_ID);
        if Outcome::from_message(&fate).is_none_or(|o| o.is_err()) {
            return "fate does not survive its message".into();
        }
        verdict = format!("emulator: {}", out.outcome.fate.name());
        let Some(m) = out.message else { continue };
        if wire::validate(&m.header, &m.payload, Some(RUN_ID)).is_err() {
            *invalid += 1;
            return "emulator output invalid".into();
        }
        match fusion_server::received::decode(&m, v.tensor_limit) {
            Err(_) => verdict = "undecodable".into(),
            Ok(r) => {
                *decoded += 1;
                verdict = "decoded".into();
                if detect_every > 0
                    && (*decoded).is_multiple_of(detect_every)
                    && let Some(d) = v.detector.as_mut()
                {
                    // The ego's own data is needed for any output: a partner's
                    // hostile map goes in beside an ego copy of itself.
                    let ego = v.scenario.ego_index();
                    let mut inputs = vec![r.clone()];
                    if r.sender != ego {
                        inputs.insert(0, fusion_server::received::Received { sender: ego, ..r });
                    }
                    verdict = match d.on_frame(m.header.frame, &inputs) {
                        Ok(()) => "detected".into(),
                        Err(_) => "detector refused".into(),
                    };
                    d.forget_outputs();
                }
            }
        }
    }
    verdict
}
