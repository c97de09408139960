//! Range and consistency checks of a typed scenario. The first failure is
//! reported with its field path, the offending value and the rule.

use super::channel::{CodecId, Jitter, LinkSpec, LossModel};
use super::schema::*;
use crate::roads::RoadNetwork;

/// One failed check.
#[derive(Debug, Clone, PartialEq)]
pub struct Failure {
    pub field: String,
    pub value: String,
    pub rule: String,
}

type Check = Result<(), Failure>;

fn fail(field: impl Into<String>, value: impl ToString, rule: impl Into<String>) -> Failure {
    Failure {
        field: field.into(),
        value: value.to_string(),
        rule: rule.into(),
    }
}

fn int_in(field: &str, v: u64, lo: u64, hi: u64) -> Check {
    if (lo..=hi).contains(&v) {
        Ok(())
    } else {
        Err(fail(field, v, format!("must be {lo}..={hi}")))
    }
}

/// Inclusive float range; NaN fails.
fn float_in(field: &str, v: f64, lo: f64, hi: f64) -> Check {
    if v >= lo && v <= hi {
        Ok(())
    } else {
        Err(fail(field, v, format!("must be {lo}..={hi}")))
    }
}

/// Float range open at the bottom: lo < v <= hi.
fn float_above(field: &str, v: f64, lo: f64, hi: f64) -> Check {
    if v > lo && v <= hi {
        Ok(())
    } else {
        Err(fail(field, v, format!("must be > {lo} and <= {hi}")))
    }
}

/// Checks every field of `s`; returns the first failure.
pub fn validate(s: &Scenario) -> Check {
    let w = &s.world;
    int_in("world.frames", w.frames, 1, 1_000_000)?;
    float_above("world.frame_rate_hz", w.frame_rate_hz, 0.0, 100.0)?;
    float_in("world.traffic_density", w.traffic_density, 0.0, 120.0)?;
    float_in("world.roadside_density", w.roadside_density, 0.0, 150.0)?;
    float_in("world.distractor_share", w.distractor_share, 0.0, 1.0)?;
    float_in("compute.agent_delay_ms", s.compute.agent_delay_ms, 0.0, 60_000.0)?;
    float_in("compute.fusion_delay_ms", s.compute.fusion_delay_ms, 0.0, 60_000.0)?;
    if let Some(r) = s.compute.fusion_reserve_ms {
        float_in("compute.fusion_reserve_ms", r, 0.0, 60_000.0)?;
    }
    if let Some(t) = s.compute.threads_per_process {
        int_in("compute.threads_per_process", t, 1, 1024)?;
    }

    if s.agents.is_empty() || s.agents.len() > 16 {
        return Err(fail("agents", s.agents.len(), "must hold 1..=16 agents"));
    }
    let egos = s.agents.iter().filter(|a| a.ego).count();
    if egos != 1 {
        return Err(fail(
            "agents",
            format!("{egos} egos"),
            "exactly one agent must have ego = true",
        ));
    }
    let roads = RoadNetwork::new(w.layout);
    for (i, a) in s.agents.iter().enumerate() {
        let p = format!("agents[{i}]");
        if a.name.is_empty()
            || !a
                .name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
        {
            return Err(fail(
                format!("{p}.name"),
                format!("{:?}", a.name),
                "must be non-empty ASCII letters, digits, '_' or '-'",
            ));
        }
        if let Some(j) = s.agents[..i].iter().position(|b| b.name == a.name) {
            return Err(fail(
                format!("{p}.name"),
                format!("{:?}", a.name),
                format!("must be unique (agents[{j}] has it too)"),
            ));
        }
        validate_placement(s, &roads, i)?;
        if a.lidar.is_none() && a.cameras.is_empty() {
            return Err(fail(
                format!("{p}.lidar"),
                "none",
                "an agent needs a LiDAR or at least one camera",
            ));
        }
        if let Some(l) = &a.lidar {
            validate_lidar(&format!("{p}.lidar"), l)?;
        }
        if a.cameras.len() > wire::MAX_CAMERAS {
            return Err(fail(
                format!("{p}.cameras"),
                a.cameras.len(),
                "must hold at most 7 cameras (what a message header can describe)",
            ));
        }
        for (k, c) in a.cameras.iter().enumerate() {
            let cp = format!("{p}.cameras[{k}]");
            if c.name.is_empty()
                || !c
                    .name
                    .chars()
                    .all(|ch| ch.is_ascii_alphanumeric() || ch == '_' || ch == '-')
            {
                return Err(fail(
                    format!("{cp}.name"),
                    format!("{:?}", c.name),
                    "must be non-empty ASCII letters, digits, '_' or '-'",
                ));
            }
            if a.cameras[..k].iter().any(|o| o.name == c.name) {
                return Err(fail(
                    format!("{cp}.name"),
                    format!("{:?}", c.name),
                    "must be unique within the agent",
                ));
            }
            validate_mount(&format!("{cp}.mount"), &c.mount)?;
            int_in(&format!("{cp}.width"), c.width as u64, 8, 4096)?;
            int_in(&format!("{cp}.height"), c.height as u64, 8, 4096)?;
            float_above(&format!("{cp}.hfov_deg"), c.hfov_deg, 1.0, 170.0)?;
        }
    }
    let shared = s.model.shared();
    if let Some(missing) = s.model.detector.needs().iter().find(|k| !shared.contains(k)) {
        return Err(fail(
            "model.detector",
            s.model.detector.name(),
            format!(
                "needs \"{}\" in model.share (it runs on what agents send; leave model.share out to share what the detector needs)",
                missing.name()
            ),
        ));
    }
    if let Some(k) = shared
        .iter()
        .find(|k| k.needs_model() && !s.model.detector.needs().contains(k))
    {
        return Err(fail(
            "model.share",
            k.name(),
            format!(
                "is computed by a trained model, and model.detector = \"{}\" does not use it",
                s.model.detector.name()
            ),
        ));
    }
    if let Some(f) = s.model.fallback {
        if f != DetectorArch::SingleLidar {
            return Err(fail(
                "model.fallback",
                f.name(),
                "only single_lidar can stand in for a cooperative detector (it runs on the ego's own points)",
            ));
        }
        if !matches!(
            s.model.detector,
            DetectorArch::Early
                | DetectorArch::PyramidLidar
                | DetectorArch::Ptp
                | DetectorArch::Coscoco
                | DetectorArch::Prgaf
        ) {
            return Err(fail(
                "model.fallback",
                f.name(),
                format!(
                    "applies to the detectors trained with partners (early, pyramid_lidar, ptp, coscoco, prgaf); model.detector = \"{}\" already detects from the ego alone when no partner arrives (set model.fallback=none)",
                    s.model.detector.name()
                ),
            ));
        }
    }
    if let Some(ms) = s.model.max_staleness_ms {
        float_in("model.max_staleness_ms", ms, 0.0, super::schema::MAX_STALENESS_MS)?;
    }
    validate_selection(s)?;
    if let Some(b) = s.model.box_extrapolation {
        if s.model.detector != DetectorArch::Late {
            return Err(fail(
                "model.box_extrapolation",
                b,
                format!(
                    "moves stale partner boxes, which only late fusion shares; model.detector = \"{}\"",
                    s.model.detector.name()
                ),
            ));
        }
        // Left out, the staleness depends on the run's time mode (realtime:
        // two frame periods), which `v2x run` checks once it knows it.
        if b && s.model.max_staleness_ms == Some(0.0) {
            return Err(fail(
                "model.box_extrapolation",
                b,
                "applies to stale boxes: set model.max_staleness_ms > 0",
            ));
        }
    }
    if s.model.stale_pose_compensation == Some(false) && s.model.max_staleness_ms == Some(0.0) {
        return Err(fail(
            "model.stale_pose_compensation",
            false,
            "applies to stale data: set model.max_staleness_ms > 0",
        ));
    }
    validate_channel(s)
}

/// `model.select` and its keys: on an arch that shares BEV features,
/// exactly one rule when `"confidence"`, none otherwise.
fn validate_selection(s: &Scenario) -> Check {
    let m = &s.model;
    let rules: Vec<(&str, String)> = [
        ("model.select_fraction", m.select_fraction.map(|v| v.to_string())),
        ("model.select_threshold", m.select_threshold.map(|v| v.to_string())),
        ("model.budget_bytes", m.budget_bytes.map(|b| b.to_string())),
    ]
    .into_iter()
    .filter_map(|(k, v)| v.map(|v| (k, v)))
    .collect();
    validate_auto_codecs(s)?;
    validate_camera_share(s)?;
    if m.select == Select::All {
        let smoothing = m
            .select_smoothing_cells
            .map(|v| ("model.select_smoothing_cells", v.to_string()));
        if let Some((key, value)) = rules.first().cloned().or(smoothing) {
            return Err(fail(key, value, "needs model.select = \"confidence\""));
        }
        return Ok(());
    }
    let shares_bev = matches!(
        m.detector,
        DetectorArch::PyramidLidar | DetectorArch::Ptp | DetectorArch::Coscoco | DetectorArch::Prgaf
    );
    if !shares_bev {
        return Err(fail(
            "model.select",
            "confidence",
            format!(
                "selects BEV feature cells, which pyramid_lidar, ptp, coscoco and prgaf share; model.detector = \"{}\" shares none",
                m.detector.name()
            ),
        ));
    }
    if rules.len() != 1 {
        return Err(fail(
            "model.select",
            "confidence",
            "needs exactly one of model.select_fraction, model.select_threshold, model.budget_bytes",
        ));
    }
    if let Some(f) = m.select_fraction {
        float_above("model.select_fraction", f, 0.0, 1.0)?;
    }
    if let Some(t) = m.select_threshold {
        float_in("model.select_threshold", t, 0.0, 1.0)?;
    }
    if let Some(sigma) = m.select_smoothing_cells {
        if m.select_threshold.is_none() {
            return Err(fail(
                "model.select_smoothing_cells",
                sigma,
                "applies to model.select_threshold",
            ));
        }
        float_above("model.select_smoothing_cells", sigma, 0.0, 16.0)?;
    }
    if let Some(BudgetBytes::Bytes(0)) = m.budget_bytes {
        return Err(fail("model.budget_bytes", 0, "must be at least 1"));
    }
    for a in s.agents.iter().filter(|a| !a.ego) {
        if s.channel.link_for(&a.name).codec.first() == Some(&CodecId::Autoencoder) {
            return Err(fail(
                format!("channel.links.{}.codec", a.name),
                "autoencoder",
                "the learned codec encodes the dense map; model.select = \"confidence\" sends cells",
            ));
        }
    }
    Ok(())
}

/// `model.camera_share_max`: a share in (0, 1], with the auto budget.
fn validate_camera_share(s: &Scenario) -> Check {
    let Some(v) = s.model.camera_share_max else {
        return Ok(());
    };
    if !(v > 0.0 && v <= 1.0) {
        return Err(fail(
            "model.camera_share_max",
            v,
            "a share of the frame's budget in (0, 1]",
        ));
    }
    if !s.model.shared().contains(&PayloadKind::CameraFeatures) {
        return Err(fail(
            "model.camera_share_max",
            v,
            format!(
                "leaves camera features out, which model.detector = \"{}\" does not share (coscoco and prgaf do)",
                s.model.detector.name()
            ),
        ));
    }
    if !s.model.budget_is_auto() {
        return Err(fail(
            "model.camera_share_max",
            v,
            "needs model.budget_bytes = \"auto\" (the share is of the budget the receiver reports size)",
        ));
    }
    Ok(())
}

/// `model.auto_codecs`: lossy stages only, each once, with the auto
/// budget, on partner links that leave the lossy stage to the sender.
fn validate_auto_codecs(s: &Scenario) -> Check {
    let m = &s.model;
    if m.auto_codecs.is_empty() {
        return Ok(());
    }
    let names = || format!("{:?}", m.auto_codecs.iter().map(|c| c.name()).collect::<Vec<_>>());
    if !m.budget_is_auto() {
        return Err(fail(
            "model.auto_codecs",
            names(),
            "needs model.budget_bytes = \"auto\"",
        ));
    }
    if let Some(c) = m.auto_codecs.iter().find(|c| !c.is_lossy()) {
        return Err(fail(
            "model.auto_codecs",
            names(),
            format!(
                "`{}` is lossless: list lossy stages (f16, int8, autoencoder); a link's lossless stages apply anyway",
                c.name()
            ),
        ));
    }
    if m.auto_codecs
        .iter()
        .enumerate()
        .any(|(i, c)| m.auto_codecs[..i].contains(c))
    {
        return Err(fail("model.auto_codecs", names(), "names a stage twice"));
    }
    for a in s.agents.iter().filter(|a| !a.ego) {
        let chain = &s.channel.link_for(&a.name).codec;
        if chain.len() >= wire::MAX_CODECS {
            return Err(fail(
                format!("channel.links.{}.codec", a.name),
                format!("{:?}", chain.iter().map(|c| c.name()).collect::<Vec<_>>()),
                format!(
                    "with model.auto_codecs at most {} stages: the sender's lossy stage comes first on the wire",
                    wire::MAX_CODECS - 1
                ),
            ));
        }
        if let Some(lossy) = chain.iter().find(|c| c.is_lossy()) {
            return Err(fail(
                format!("channel.links.{}.codec", a.name),
                format!("{:?}", chain.iter().map(|c| c.name()).collect::<Vec<_>>()),
                format!(
                    "with model.auto_codecs the sender picks the lossy stage each frame; drop `{}` from the link's chain",
                    lossy.name()
                ),
            ));
        }
    }
    Ok(())
}

fn validate_channel(s: &Scenario) -> Check {
    let c = &s.channel;
    if let Some(m) = c.shared_medium_mbps {
        float_above("channel.shared_medium_mbps", m, 0.0, 100_000.0)?;
    }
    validate_link("channel.default", &c.default)?;
    validate_schedule("channel.default", &c.default, s.world.frames)?;
    let mut previous: Option<u64> = None;
    for (k, step) in c.schedule.iter().enumerate() {
        let p = format!("channel.schedule[{k}]");
        step_frame(&p, step.from_frame, previous, s.world.frames)?;
        float_above(
            &format!("{p}.shared_medium_mbps"),
            step.shared_medium_mbps,
            0.0,
            100_000.0,
        )?;
        previous = Some(step.from_frame);
    }
    for (name, spec) in &c.links {
        let p = format!("channel.links.{name}");
        if s.agent_index(name).is_none() {
            let names: Vec<&str> = s.agents.iter().map(|a| a.name.as_str()).collect();
            return Err(fail(
                p,
                "table",
                format!("names no agent (agents: {})", names.join(", ")),
            ));
        }
        validate_link(&p, spec)?;
        validate_schedule(&p, spec, s.world.frames)?;
    }
    // A link table overrides the default one field by field: the merged
    // link must hold together too (an overhead from the default, an MTU from
    // the link's own table).
    for a in &s.agents {
        let l = c.link_for(&a.name);
        if l.fragment_overhead_bytes >= l.mtu_bytes {
            return Err(fail(
                format!("channel.links.{}", a.name),
                format!(
                    "fragment_overhead_bytes {} with mtu_bytes {}",
                    l.fragment_overhead_bytes, l.mtu_bytes
                ),
                "the fragment overhead (here or in channel.default) must be below the link's mtu_bytes",
            ));
        }
    }
    // The learned autoencoder compresses the learned BEV features, with the detector's own codec.
    let autoencodes = |l: &LinkSpec| l.codec.as_ref().and_then(|c| c.first()) == Some(&CodecId::Autoencoder);
    let first = std::iter::once(("channel.default".to_string(), &c.default))
        .chain(c.links.iter().map(|(n, l)| (format!("channel.links.{n}"), l)))
        .find(|(_, l)| autoencodes(l));
    if let Some((p, _)) = first
        && !s.model.shared().contains(&PayloadKind::BevFeatures)
    {
        return Err(fail(
            format!("{p}.codec"),
            "autoencoder",
            "compresses the learned BEV features (bev_features): set model.detector to pyramid_lidar, ptp, coscoco or prgaf and model.weights to a model trained with --autoencoder",
        ));
    }
    Ok(())
}

/// A step's frame: of the run, after the step before it.
fn step_frame(p: &str, frame: u64, previous: Option<u64>, frames: u64) -> Check {
    if frame >= frames {
        return Err(fail(
            format!("{p}.from_frame"),
            frame,
            format!("must be a frame of the run (below world.frames = {frames})"),
        ));
    }
    if let Some(before) = previous
        && frame <= before
    {
        return Err(fail(
            format!("{p}.from_frame"),
            frame,
            format!("must come after the step before it (from_frame {before}): steps go in frame order"),
        ));
    }
    Ok(())
}

/// A link's schedule: steps in frame order, of the run, each field in its range.
fn validate_schedule(p: &str, l: &LinkSpec, frames: u64) -> Check {
    let mut previous = None;
    for (k, step) in l.schedule.iter().flatten().enumerate() {
        let sp = format!("{p}.schedule[{k}]");
        step_frame(&sp, step.from_frame, previous, frames)?;
        previous = Some(step.from_frame);
        validate_link(
            &sp,
            &LinkSpec {
                rate_mbps: step.rate_mbps,
                latency_ms: step.latency_ms,
                jitter: step.jitter,
                loss: step.loss,
                ..LinkSpec::default()
            },
        )?;
    }
    Ok(())
}

fn validate_link(p: &str, l: &LinkSpec) -> Check {
    if let Some(v) = l.rate_mbps {
        float_above(&format!("{p}.rate_mbps"), v, 0.0, 100_000.0)?;
    }
    if let Some(v) = l.latency_ms {
        float_in(&format!("{p}.latency_ms"), v, 0.0, 10_000.0)?;
    }
    if let Some(v) = l.deadline_ms {
        float_above(&format!("{p}.deadline_ms"), v, 0.0, 100_000.0)?;
    }
    if let Some(v) = l.mtu_bytes {
        int_in(&format!("{p}.mtu_bytes"), v as u64, 64, 65_535)?;
    }
    let mtu = l.mtu_bytes.unwrap_or(1500);
    if let Some(v) = l.fragment_overhead_bytes
        && v >= mtu
    {
        return Err(fail(
            format!("{p}.fragment_overhead_bytes"),
            v,
            format!("must be below mtu_bytes ({mtu})"),
        ));
    }
    if let Some(v) = l.queue_bytes {
        int_in(&format!("{p}.queue_bytes"), v, 1, 1 << 40)?;
    }
    if let Some(v) = l.frame_budget_bytes {
        int_in(&format!("{p}.frame_budget_bytes"), v, 1, 1 << 40)?;
    }
    if let Some(v) = l.discard_after_ms {
        float_in(&format!("{p}.discard_after_ms"), v, 1.0, 60_000.0)?;
    }
    if let Some(v) = l.zlib_level {
        int_in(&format!("{p}.zlib_level"), v as u64, 0, 9)?;
    }
    match l.jitter {
        Some(Jitter::Uniform { ms }) | Some(Jitter::Normal { ms }) => {
            float_in(&format!("{p}.jitter.ms"), ms, 0.0, 10_000.0)?
        }
        Some(Jitter::Pareto { ms, shape }) => {
            float_in(&format!("{p}.jitter.ms"), ms, 0.0, 10_000.0)?;
            float_above(&format!("{p}.jitter.shape"), shape, 1.0, 100.0)?;
        }
        _ => {}
    }
    match l.loss {
        Some(LossModel::Bernoulli { p: q }) => float_in(&format!("{p}.loss.p"), q, 0.0, 1.0)?,
        Some(LossModel::GilbertElliott {
            p_gb,
            p_bg,
            loss_good,
            loss_bad,
        }) => {
            for (k, v) in [
                ("p_gb", p_gb),
                ("p_bg", p_bg),
                ("loss_good", loss_good),
                ("loss_bad", loss_bad),
            ] {
                float_in(&format!("{p}.loss.{k}"), v, 0.0, 1.0)?;
            }
        }
        _ => {}
    }
    if let Some(n) = l.pose_noise {
        float_in(&format!("{p}.pose_noise.sigma_p_m"), n.sigma_p_m, 0.0, 100.0)?;
        float_in(&format!("{p}.pose_noise.sigma_r_deg"), n.sigma_r_deg, 0.0, 180.0)?;
    }
    if let Some(chain) = &l.codec {
        if chain.len() > 4 {
            return Err(fail(format!("{p}.codec"), format!("{chain:?}"), "at most 4 stages"));
        }
        let lossy = |c: &CodecId| c.is_lossy();
        if chain.iter().skip(1).any(lossy) {
            return Err(fail(
                format!("{p}.codec"),
                format!("{chain:?}"),
                "a lossy stage (f16, int8, autoencoder) may only come first",
            ));
        }
    }
    Ok(())
}

fn validate_placement(s: &Scenario, roads: &RoadNetwork, i: usize) -> Check {
    let a = &s.agents[i];
    let p = format!("agents[{i}]");
    match a.kind {
        AgentKind::Vehicle => {
            for (name, present) in [("position", a.position.is_some()), ("yaw_deg", a.yaw_deg.is_some())] {
                if present {
                    return Err(fail(
                        format!("{p}.{name}"),
                        "set",
                        "only roadside units have a position/yaw_deg; vehicles use lane, start_m, speed_mps",
                    ));
                }
            }
            let lanes = roads.lanes().len();
            let lane = a.lane.ok_or_else(|| {
                fail(
                    format!("{p}.lane"),
                    "missing",
                    format!(
                        "vehicles need a lane 0..={} ({} layout)",
                        lanes - 1,
                        s.world.layout.name()
                    ),
                )
            })?;
            int_in(&format!("{p}.lane"), lane as u64, 0, lanes as u64 - 1)?;
            let length = roads.lanes()[lane].length();
            let start = a.start_m.unwrap_or(0.0);
            float_in(&format!("{p}.start_m"), start, 0.0, length)?;
            let speed = a.speed_mps.unwrap_or(0.0);
            float_in(&format!("{p}.speed_mps"), speed, 0.0, 40.0)?;
            for (j, b) in s.agents[..i].iter().enumerate() {
                if b.kind != AgentKind::Vehicle || b.lane != Some(lane) {
                    continue;
                }
                if b.speed_mps.unwrap_or(0.0) != speed {
                    return Err(fail(
                        format!("{p}.speed_mps"),
                        speed,
                        format!(
                            "must equal agents[{j}].speed_mps ({}) since both drive in lane {lane}",
                            b.speed_mps.unwrap_or(0.0)
                        ),
                    ));
                }
                let gap = (b.start_m.unwrap_or(0.0) - start).abs();
                if gap < 12.0 {
                    return Err(fail(
                        format!("{p}.start_m"),
                        start,
                        format!("must be at least 12 m from agents[{j}] in the same lane"),
                    ));
                }
            }
        }
        AgentKind::Rsu => {
            for (name, present) in [
                ("lane", a.lane.is_some()),
                ("start_m", a.start_m.is_some()),
                ("speed_mps", a.speed_mps.is_some()),
            ] {
                if present {
                    return Err(fail(
                        format!("{p}.{name}"),
                        "set",
                        "roadside units stand still; use position and yaw_deg",
                    ));
                }
            }
            let pos = a.position.ok_or_else(|| {
                fail(
                    format!("{p}.position"),
                    "missing",
                    "roadside units need position = [x, y]",
                )
            })?;
            for (k, v) in pos.iter().enumerate() {
                float_in(&format!("{p}.position[{k}]"), *v, -500.0, 500.0)?;
            }
            float_in(&format!("{p}.yaw_deg"), a.yaw_deg.unwrap_or(0.0), -360.0, 360.0)?;
        }
    }
    Ok(())
}

fn validate_mount(p: &str, m: &Mount) -> Check {
    float_in(&format!("{p}.x"), m.x, -20.0, 20.0)?;
    float_in(&format!("{p}.y"), m.y, -20.0, 20.0)?;
    float_in(&format!("{p}.z"), m.z, 0.1, 30.0)?;
    float_in(&format!("{p}.yaw_deg"), m.yaw_deg, -360.0, 360.0)?;
    float_in(&format!("{p}.pitch_deg"), m.pitch_deg, -90.0, 90.0)?;
    float_in(&format!("{p}.roll_deg"), m.roll_deg, -180.0, 180.0)
}

fn validate_lidar(p: &str, l: &LidarSpec) -> Check {
    validate_mount(&format!("{p}.mount"), &l.mount)?;
    int_in(&format!("{p}.beams"), l.beams as u64, 1, 512)?;
    let [lo, hi] = l.vertical_fov_deg;
    float_in(&format!("{p}.vertical_fov_deg[0]"), lo, -90.0, 90.0)?;
    float_in(&format!("{p}.vertical_fov_deg[1]"), hi, -90.0, 90.0)?;
    if hi < lo || (hi == lo && l.beams > 1) {
        return Err(fail(
            format!("{p}.vertical_fov_deg"),
            format!("[{lo}, {hi}]"),
            "must be [lowest, highest] with lowest < highest (equal only for one beam)",
        ));
    }
    float_above(&format!("{p}.horizontal_fov_deg"), l.horizontal_fov_deg, 0.0, 360.0)?;
    int_in(&format!("{p}.azimuth_steps"), l.azimuth_steps as u64, 1, 8192)?;
    float_above(&format!("{p}.max_range_m"), l.max_range_m, 0.0, 500.0)?;
    float_in(&format!("{p}.range_noise_m"), l.range_noise_m, 0.0, 1.0)?;
    if !(l.dropout >= 0.0 && l.dropout < 1.0) {
        return Err(fail(format!("{p}.dropout"), l.dropout, "must be >= 0 and < 1"));
    }
    Ok(())
}
