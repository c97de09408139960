//! The tables of `v2x tables` beyond Table 1 with what a comparison needs:
//! Table 2 (sensor mixes), Fig. 6 (pose noise), Fig. 5 (agents) and the
//! lossy codecs of the shared map, each AP50 with a 95% interval from
//! resampling the val split's worlds, and the paired differences
//! docs/results.md discusses across those settings (a LiDAR-only or
//! camera-only partner, a model alone against the single agent, what pose
//! noise costs, early fusion's fragility, what a codec costs), each with
//! its interval from resampling the same worlds for both
//! (`perception::bootstrap`).

use anyhow::Result;
use perception::bootstrap::{ApWithIntervals, RESAMPLES, SEED, ap_intervals, paired_difference, with_interval};
use perception::eval::FrameDetections;
use serde::Serialize;

/// What a model was evaluated under, beyond Table 1's default.
#[derive(Debug, Clone, PartialEq)]
pub enum Setting {
    /// Table 1: the model's own mix, true poses, every agent.
    Default,
    /// A sensor mix of Table 2 ("LC+L").
    Mix(&'static str),
    /// Pose noise sigma_p (m) = sigma_r (deg) (Fig. 6).
    Sigma(f64),
    /// The first k agents take part (Fig. 5).
    Agents(usize),
    /// ptp with every partner's map through a lossy codec chain.
    Codec(String),
}

impl Setting {
    /// How a table names it.
    pub fn name(&self) -> String {
        match self {
            Setting::Default => "Table 1".to_string(),
            Setting::Mix(m) => format!("mix {m}"),
            Setting::Sigma(s) => format!("sigma {s}"),
            Setting::Agents(1) => "1 agent".to_string(),
            Setting::Agents(k) => format!("{k} agents"),
            Setting::Codec(c) => format!("codec {c}"),
        }
    }
}

/// The scored frames of `model` under a setting, if it was evaluated.
pub type FramesOf<'a> = dyn Fn(&str, &Setting) -> Option<Vec<FrameDetections>> + 'a;

/// One table: rows of models, columns of settings, AP with intervals
/// where the model could run the setting.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Grid {
    pub title: String,
    pub columns: Vec<String>,
    pub rows: Vec<GridRow>,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GridRow {
    pub model: String,
    pub cells: Vec<Option<ApWithIntervals>>,
}

/// A model under one setting minus another (or the same) model under another.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SettingDifference {
    /// What the difference asks, in words.
    pub question: &'static str,
    pub model: String,
    pub setting: String,
    pub against: String,
    pub against_setting: String,
    pub difference: ApWithIntervals,
    /// "above" / "below" / "inconclusive" on AP50.
    pub verdict: &'static str,
}

/// The grids and the differences across settings.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct SettingsTrust {
    pub grids: Vec<Grid>,
    pub differences: Vec<SettingDifference>,
}

/// Which models and settings the tables evaluated.
pub struct Evaluated<'a> {
    /// Table 2's archs and mixes.
    pub table2_archs: &'a [&'a str],
    pub mixes: &'a [&'static str],
    /// The archs (and variants) of Fig. 5 and 6.
    pub sweep_labels: &'a [&'a str],
    /// Fig. 6's noise levels.
    pub noise: &'a [f64],
    /// Fig. 5's largest agent count.
    pub max_agents: usize,
    /// The lossy codec chains the compression table scores ptp through.
    pub codecs: &'a [String],
}

/// The RG-Attn architectures.
const RG_ATTN: [&str; 3] = ["ptp", "coscoco", "prgaf"];

/// One pair: (question, model, setting, against, its setting).
type Pair = (&'static str, String, Setting, String, Setting);

/// The pairs docs/results.md discusses beyond Table 1.
fn pairs(e: &Evaluated) -> Vec<Pair> {
    let mut out: Vec<Pair> = Vec::new();
    let mut add = |q: &'static str, a: &str, sa: Setting, b: &str, sb: Setting| {
        out.push((q, a.to_string(), sa, b.to_string(), sb));
    };
    let has_mix = |m: &str| e.mixes.contains(&m);
    for arch in RG_ATTN.iter().filter(|a| e.table2_archs.contains(a)) {
        if has_mix("LC+L") && has_mix("LC+LC") {
            add(
                "a LiDAR-only partner",
                arch,
                Setting::Mix("LC+L"),
                arch,
                Setting::Mix("LC+LC"),
            );
        }
        if has_mix("LC+C") && has_mix("LC") {
            add(
                "a camera-only partner",
                arch,
                Setting::Mix("LC+C"),
                arch,
                Setting::Mix("LC"),
            );
        }
        if has_mix("LC") && has_mix("L") {
            add(
                "the ego's own cameras, alone",
                arch,
                Setting::Mix("LC"),
                arch,
                Setting::Mix("L"),
            );
        }
    }
    if has_mix("L") {
        for arch in ["pyramid_lidar", "ptp", "coscoco", "prgaf"]
            .iter()
            .filter(|a| e.table2_archs.contains(a))
        {
            add(
                "alone on LiDAR, against the single agent",
                arch,
                Setting::Mix("L"),
                "single_lidar",
                Setting::Default,
            );
        }
    }
    let noisiest = e
        .noise
        .iter()
        .copied()
        .filter(|s| *s > 0.0)
        .fold(None, |m: Option<f64>, s| Some(m.map_or(s, |m| m.max(s))));
    if let Some(s) = noisiest {
        for label in e.sweep_labels {
            add(
                "what pose noise costs",
                label,
                Setting::Sigma(s),
                label,
                Setting::Default,
            );
        }
        for label in e
            .sweep_labels
            .iter()
            .filter(|l| !["early", super::tables::EARLY_ON_SINGLE].contains(l))
        {
            add(
                "under pose noise, against early fusion",
                label,
                Setting::Sigma(s),
                "early",
                Setting::Sigma(s),
            );
        }
        // The paper's Fig. 6 (RG-Attn ahead of the others under pose noise), at the largest noise.
        for label in RG_ATTN.iter().filter(|l| e.sweep_labels.contains(l)) {
            for other in ["pyramid_lidar", "late"] {
                add(
                    "under pose noise, RG-Attn against a baseline",
                    label,
                    Setting::Sigma(s),
                    other,
                    Setting::Sigma(s),
                );
            }
        }
    }
    if e.max_agents > 1 {
        for label in e.sweep_labels.iter().filter(|l| **l != super::tables::EARLY_ON_SINGLE) {
            add(
                "alone with its own sensors, against the single agent",
                label,
                Setting::Agents(1),
                "single_lidar",
                Setting::Default,
            );
        }
        // The paper's Fig. 5 (RG-Attn's lead at every agent count): alone; with every agent it is Table 1's.
        for label in RG_ATTN.iter().filter(|l| e.sweep_labels.contains(l)) {
            add(
                "alone, RG-Attn against the LiDAR-only pyramid",
                label,
                Setting::Agents(1),
                "pyramid_lidar",
                Setting::Agents(1),
            );
        }
    }
    for c in e.codecs {
        add(
            "what a lossy codec costs",
            "ptp",
            Setting::Codec(c.clone()),
            "ptp",
            Setting::Default,
        );
    }
    out
}

/// Intervals of every evaluated setting and the differences of the pairs
/// whose both sides were evaluated on the same frames.
pub fn settings(e: &Evaluated, frames_of: &FramesOf) -> Result<SettingsTrust> {
    let grid = |title: &str, models: &[&str], settings: &[Setting]| -> Result<Grid> {
        let mut rows = Vec::new();
        for m in models {
            let mut cells = Vec::new();
            for s in settings {
                cells.push(match frames_of(m, s) {
                    Some(f) if !f.is_empty() => Some(ap_intervals(&f, RESAMPLES, SEED)?),
                    _ => None,
                });
            }
            if cells.iter().any(Option::is_some) {
                rows.push(GridRow {
                    model: m.to_string(),
                    cells,
                });
            }
        }
        Ok(Grid {
            title: title.to_string(),
            columns: settings.iter().map(Setting::name).collect(),
            rows,
        })
    };
    let mixes: Vec<Setting> = e.mixes.iter().map(|m| Setting::Mix(m)).collect();
    let sigmas: Vec<Setting> = e.noise.iter().map(|&s| Setting::Sigma(s)).collect();
    let agents: Vec<Setting> = (1..=e.max_agents).map(Setting::Agents).collect();
    let codecs: Vec<Setting> = std::iter::once(Setting::Default)
        .chain(e.codecs.iter().cloned().map(Setting::Codec))
        .collect();
    let mut t = SettingsTrust::default();
    t.grids.push(grid(
        "Table 2 with 95% intervals (AP50; `/`: the arch cannot run the mix)",
        e.table2_archs,
        &mixes,
    )?);
    t.grids.push(grid(
        "Fig. 6 with 95% intervals (AP50; sigma_p (m) = sigma_r (deg))",
        e.sweep_labels,
        &sigmas,
    )?);
    t.grids
        .push(grid("Fig. 5 with 95% intervals (AP50)", e.sweep_labels, &agents)?);
    if !e.codecs.is_empty() {
        t.grids.push(grid(
            "Compression with 95% intervals (ptp, AP50; Table 1: no lossy stage)",
            &["ptp"],
            &codecs,
        )?);
    }
    for (question, a, sa, b, sb) in pairs(e) {
        let (Some(fa), Some(fb)) = (frames_of(&a, &sa), frames_of(&b, &sb)) else {
            continue;
        };
        // Both sides score the same val frames; a pair that does not is left out.
        if let Ok(difference) = paired_difference(&fa, &fb, RESAMPLES, SEED) {
            t.differences.push(SettingDifference {
                question,
                verdict: difference.ap50_verdict(),
                model: a,
                setting: sa.name(),
                against: b,
                against_setting: sb.name(),
                difference,
            });
        }
    }
    Ok(t)
}

impl SettingsTrust {
    /// The sections of tables.md.
    pub fn markdown(&self) -> String {
        let mut s = String::new();
        for g in self.grids.iter().filter(|g| !g.rows.is_empty()) {
            s += &format!("\n## {}\n\n| model |", g.title);
            for c in &g.columns {
                s += &format!(" {c} |");
            }
            s += "\n|---|";
            s += &"---|".repeat(g.columns.len());
            s += "\n";
            for r in &g.rows {
                s += &format!("| {} |", r.model);
                for c in &r.cells {
                    s += &match c {
                        Some(a) => format!(" {} |", with_interval(a.ap50, a.ap50_ci)),
                        None => " / |".to_string(),
                    };
                }
                s += "\n";
            }
        }
        if !self.differences.is_empty() {
            s += "\n## Paired differences across sensor mixes, pose noise, agents and codecs (model minus reference on the same frames; AP50 \"above\" / \"below\" only where its interval excludes 0)\n\n| question | model | setting | against | setting | AP30 difference | AP50 difference | AP70 difference | AP50 |\n|---|---|---|---|---|---|---|---|---|\n";
            for d in &self.differences {
                let x = &d.difference;
                s += &format!(
                    "| {} | {} | {} | {} | {} | {} | {} |\n",
                    d.question,
                    d.model,
                    d.setting,
                    d.against,
                    d.against_setting,
                    x.cells(),
                    d.verdict
                );
            }
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use perception::boxes::{Box3, Detection};

    /// `worlds` worlds of 2 frames, each with one car; detected (score 0.9,
    /// on the car) in the frames `hit` says, a false positive otherwise.
    fn frames(worlds: u64, hit: impl Fn(u64, u64) -> bool) -> Vec<FrameDetections> {
        let car = Box3 {
            x: 10.0,
            y: 0.0,
            z: 0.8,
            l: 4.5,
            w: 1.9,
            h: 1.6,
            yaw: 0.0,
        };
        let mut out = Vec::new();
        for seed in 0..worlds {
            for frame in 0..2 {
                let at = if hit(seed, frame) {
                    car
                } else {
                    Box3 { x: -20.0, ..car }
                };
                out.push(FrameDetections {
                    seed,
                    frame,
                    agent: "ego".into(),
                    detections: vec![Detection { bbox: at, score: 0.9 }],
                    gt: vec![car],
                });
            }
        }
        out
    }

    #[test]
    fn pairs_across_settings_are_scored_where_both_sides_ran() {
        let e = Evaluated {
            table2_archs: &["ptp"],
            mixes: &["L", "LC", "LC+C", "LC+L", "LC+LC"],
            sweep_labels: &["early", "ptp", "pyramid_lidar"],
            noise: &[0.0, 0.6],
            max_agents: 2,
            codecs: &["int8 + zlib".to_string()],
        };
        // ptp finds every car with every partner, half of them alone;
        // early fusion loses every car under noise; the single agent half.
        let lookup = |m: &str, s: &Setting| -> Option<Vec<FrameDetections>> {
            match (m, s) {
                ("ptp", Setting::Mix("L" | "LC") | Setting::Agents(1)) => Some(frames(10, |_, f| f == 0)),
                ("ptp", Setting::Mix("LC+C")) => None,
                ("ptp", _) => Some(frames(10, |_, _| true)),
                ("early", Setting::Sigma(s)) if *s > 0.0 => Some(frames(10, |_, _| false)),
                ("early", _) => Some(frames(10, |_, _| true)),
                ("single_lidar", Setting::Default) => Some(frames(10, |_, f| f == 0)),
                ("pyramid_lidar", Setting::Sigma(s)) if *s > 0.0 => Some(frames(10, |w, _| w < 5)),
                ("pyramid_lidar", _) => Some(frames(10, |_, f| f == 0)),
                _ => None,
            }
        };
        let t = settings(&e, &lookup).unwrap();
        let find = |q: &str, m: &str| {
            t.differences
                .iter()
                .find(|d| d.question == q && d.model == m)
                .unwrap_or_else(|| panic!("{q} {m}: {:?}", t.differences))
        };
        // The LiDAR-only partner costs nothing here; alone ptp is the single agent.
        assert_eq!(find("a LiDAR-only partner", "ptp").difference.ap50, 0.0);
        assert_eq!(find("a LiDAR-only partner", "ptp").verdict, "inconclusive");
        assert_eq!(
            find("alone on LiDAR, against the single agent", "ptp").difference.ap50,
            0.0
        );
        // Early fusion loses everything under noise, ptp nothing.
        let early = find("what pose noise costs", "early");
        assert!(early.difference.ap50 < -0.9 && early.verdict == "below", "{early:?}");
        let against = find("under pose noise, against early fusion", "ptp");
        assert!(
            against.verdict == "above" && against.setting == "sigma 0.6",
            "{against:?}"
        );
        // Against the pyramid under noise (half its worlds lost) and alone (the same).
        let noisy = find("under pose noise, RG-Attn against a baseline", "ptp");
        assert!(
            noisy.against == "pyramid_lidar" && noisy.verdict == "above",
            "{noisy:?}"
        );
        let alone = find("alone, RG-Attn against the LiDAR-only pyramid", "ptp");
        assert_eq!((alone.difference.ap50, alone.verdict), (0.0, "inconclusive"));
        // The mix ptp did not run leaves its pair and its cell out.
        assert!(t.differences.iter().all(|d| d.question != "a camera-only partner"));
        let t2 = &t.grids[0];
        assert_eq!(t2.columns[2], "mix LC+C");
        assert!(t2.rows[0].cells[2].is_none() && t2.rows[0].cells[4].is_some());
        assert_eq!(t.grids[3].columns, vec!["Table 1", "codec int8 + zlib"]);
        let md = t.markdown();
        let row = md
            .lines()
            .skip_while(|l| !l.starts_with("## Table 2 with 95% intervals"))
            .find(|l| l.starts_with("| ptp |"))
            .unwrap();
        assert_eq!(row.split(" | ").nth(3), Some("/"), "{row}");
        assert!(
            md.contains("| a LiDAR-only partner | ptp | mix LC+L | ptp | mix LC+LC |"),
            "{md}"
        );
    }
}
