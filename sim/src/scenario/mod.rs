//! Scenario files: loading, `--set` overrides, schema and validation.
//!
//! Every error names the file, the field path and what is allowed, e.g.
//! `scenarios/x.toml: agents[1].lidar.beams = 0: must be 1..=512`.

pub mod channel;
mod overrides;
mod schema;
mod validate;

pub use channel::ChannelConfig;
pub use overrides::Override;
pub use schema::*;

use std::path::{Path, PathBuf};

/// Why a scenario could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    /// The file could not be read.
    #[error("{file}: cannot read: {source}")]
    Io {
        file: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The file is not valid TOML.
    #[error("{file}: invalid TOML: {message}")]
    Syntax { file: PathBuf, message: String },
    /// A field is unknown, missing or of the wrong type.
    #[error("{file}: {field}: {message}")]
    Schema {
        file: PathBuf,
        field: String,
        message: String,
    },
    /// A field holds a value outside what is allowed.
    #[error("{file}: {field} = {value}: {rule}{}", if *.from_set { " (set by --set)" } else { "" })]
    Invalid {
        file: PathBuf,
        field: String,
        value: String,
        rule: String,
        from_set: bool,
    },
    /// A `--set` argument is malformed or addresses nothing.
    #[error("--set {arg}: {message}")]
    BadOverride { arg: String, message: String },
}

/// The largest scenario file read (shipped ones are a few KB).
pub const MAX_SCENARIO_BYTES: u64 = 4 << 20;

/// Reads, overrides and validates a scenario file.
pub fn load(file: &Path, overrides: &[String]) -> Result<Scenario, ScenarioError> {
    let io = |source| ScenarioError::Io {
        file: file.to_path_buf(),
        source,
    };
    let bytes = crate::files::read_bounded(file, MAX_SCENARIO_BYTES).map_err(io)?;
    let text = String::from_utf8(bytes)
        .map_err(|e| io(std::io::Error::new(std::io::ErrorKind::InvalidData, e.to_string())))?;
    from_toml_str(&text, file, overrides)
}

/// Parses scenario text; `file` is only used in error messages.
pub fn from_toml_str(text: &str, file: &Path, overrides: &[String]) -> Result<Scenario, ScenarioError> {
    let mut doc: toml::Table = text.parse().map_err(|e: toml::de::Error| ScenarioError::Syntax {
        file: file.to_path_buf(),
        message: e.to_string().trim().replace('\n', " "),
    })?;
    let mut parsed = Vec::with_capacity(overrides.len());
    for raw in overrides {
        let ov = Override::parse(raw).map_err(|message| ScenarioError::BadOverride {
            arg: raw.clone(),
            message,
        })?;
        ov.apply(&mut doc).map_err(|message| ScenarioError::BadOverride {
            arg: raw.clone(),
            message,
        })?;
        parsed.push(ov);
    }
    let scenario: Scenario = serde_path_to_error::deserialize(toml::Value::Table(doc)).map_err(|e| {
        let field = e.path().to_string();
        let message = e.into_inner().to_string().trim().replace('\n', " ");
        // The TOML deserializer may repeat the path we already print first.
        let message = message
            .strip_suffix(&format!(" in `{field}`"))
            .map(str::to_string)
            .unwrap_or(message);
        let from_set = parsed
            .iter()
            .any(|o| field.starts_with(&o.path) || o.path.starts_with(&field));
        ScenarioError::Schema {
            file: file.to_path_buf(),
            field,
            message: if from_set {
                format!("{message} (set by --set)")
            } else {
                message
            },
        }
    })?;
    validate::validate(&scenario).map_err(|v| ScenarioError::Invalid {
        file: file.to_path_buf(),
        from_set: parsed.iter().any(|o| o.path == v.field),
        field: v.field,
        value: v.value,
        rule: v.rule,
    })?;
    Ok(scenario)
}

#[cfg(test)]
mod tests {
    use super::*;
    use channel::CodecId;

    const MINIMAL: &str = r#"
        [world]
        seed = 3
        layout = "intersection"
        traffic_density = 20.0
        distractor_share = 0.3
        frame_rate_hz = 10.0
        frames = 5

        [[agents]]
        name = "car"
        kind = "vehicle"
        ego = true
        lane = 0
        start_m = 50.0
        speed_mps = 8.0
        [agents.lidar]
        mount = { z = 1.9 }
        beams = 32
        vertical_fov_deg = [-25.0, 5.0]
        horizontal_fov_deg = 360.0
        azimuth_steps = 512
        max_range_m = 100.0

        [[agents]]
        name = "rsu"
        kind = "rsu"
        position = [12.0, 12.0]
        yaw_deg = 225.0
        [agents.lidar]
        mount = { z = 5.5, pitch_deg = 10.0 }
        beams = 64
        vertical_fov_deg = [-30.0, 10.0]
        horizontal_fov_deg = 100.0
        azimuth_steps = 512
        max_range_m = 120.0
    "#;

    fn parse(text: &str, sets: &[&str]) -> Result<Scenario, String> {
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        from_toml_str(text, Path::new("scenarios/x.toml"), &sets).map_err(|e| e.to_string())
    }

    #[test]
    fn minimal_scenario_loads() {
        let s = parse(MINIMAL, &[]).unwrap();
        assert_eq!(s.agents.len(), 2);
        assert_eq!(s.ego_index(), 0);
        assert_eq!(s.world.roadside_density, 40.0);
        assert_eq!(s.frame_time_us(3), 300_000);
    }

    #[test]
    fn out_of_range_value_names_file_field_and_rule() {
        let text = MINIMAL.replace("beams = 64", "beams = 0");
        assert_eq!(
            parse(&text, &[]).unwrap_err(),
            "scenarios/x.toml: agents[1].lidar.beams = 0: must be 1..=512"
        );
    }

    #[test]
    fn a_link_is_checked_after_merging_with_the_default() {
        // Regression: each table alone was valid, the merged link put 66.9 MB
        // on the air per 67 KB message.
        let err = parse(
            MINIMAL,
            &[
                "channel.default.fragment_overhead_bytes=1000",
                "channel.links.rsu.mtu_bytes=500",
            ],
        )
        .unwrap_err();
        assert!(
            err.contains("channel.links.rsu = fragment_overhead_bytes 1000 with mtu_bytes 500: the fragment overhead"),
            "{err}"
        );
        assert!(parse(MINIMAL, &["channel.default.fragment_overhead_bytes=1000"]).is_ok());
    }

    #[test]
    fn set_goes_through_the_same_validation() {
        assert_eq!(
            parse(MINIMAL, &["agents[1].lidar.beams=0"]).unwrap_err(),
            "scenarios/x.toml: agents[1].lidar.beams = 0: must be 1..=512 (set by --set)"
        );
        let s = parse(MINIMAL, &["world.seed=99", "world.frames=7"]).unwrap();
        assert_eq!((s.world.seed, s.world.frames), (99, 7));
    }

    #[test]
    fn unknown_key_is_rejected_with_its_path() {
        let text = MINIMAL.replace("frames = 5", "frames = 5\nfrmaes = 6");
        let err = parse(&text, &[]).unwrap_err();
        assert!(
            err.starts_with("scenarios/x.toml: world.frmaes: unknown field `frmaes`"),
            "{err}"
        );
        let err = parse(MINIMAL, &["agents[0].lidar.bems=3"]).unwrap_err();
        assert!(
            err.starts_with("scenarios/x.toml: agents[0].lidar.bems: unknown field `bems`"),
            "{err}"
        );
        assert!(err.ends_with("(set by --set)"), "{err}");
    }

    #[test]
    fn wrong_type_and_bad_override_are_reported() {
        let err = parse(MINIMAL, &["world.seed=abc"]).unwrap_err();
        assert!(err.starts_with("scenarios/x.toml: world.seed: invalid type"), "{err}");
        assert_eq!(
            parse(MINIMAL, &["agents[9].lane=1"]).unwrap_err(),
            "--set agents[9].lane=1: agents[9]: index out of range (agents has 2 entries)"
        );
        assert_eq!(
            parse(MINIMAL, &["world.seed"]).unwrap_err(),
            "--set world.seed: expected key.path=value"
        );
    }

    #[test]
    fn channel_settings_are_validated_and_reachable_with_set() {
        let s = parse(
            MINIMAL,
            &["channel.default.rate_mbps=6", "channel.links.rsu.latency_ms=50"],
        )
        .unwrap();
        assert_eq!(s.channel.link_for("rsu").rate_mbps, 6.0);
        assert_eq!(s.channel.link_for("rsu").latency_ms, 50.0);
        assert_eq!(s.channel.link_for("car").latency_ms, 10.0);
        assert_eq!(
            parse(MINIMAL, &["channel.default.rate_mbps=0"]).unwrap_err(),
            "scenarios/x.toml: channel.default.rate_mbps = 0: must be > 0 and <= 100000 (set by --set)"
        );
        assert_eq!(
            parse(MINIMAL, &["channel.links.bus.rate_mbps=3"]).unwrap_err(),
            "scenarios/x.toml: channel.links.bus = table: names no agent (agents: car, rsu)"
        );
        let err = parse(MINIMAL, &[r#"channel.default.codec=["lz4", "int8"]"#]).unwrap_err();
        assert!(
            err.contains("channel.default.codec") && err.contains("may only come first"),
            "{err}"
        );
        let err = parse(MINIMAL, &[r#"channel.default.loss={ kind = "bernoulli", p = 2.0 }"#]).unwrap_err();
        assert!(
            err.starts_with("scenarios/x.toml: channel.default.loss.p = 2: must be 0..=1"),
            "{err}"
        );
        let err = parse(MINIMAL, &["channel.default.jiter=3"]).unwrap_err();
        assert!(err.contains("channel.default.jiter: unknown field"), "{err}");
        assert_eq!(
            parse(MINIMAL, &["channel.links.rsu.discard_after_ms=100"])
                .unwrap()
                .channel
                .link_for("rsu")
                .discard_after_us(),
            Some(100_000.0)
        );
        let err = parse(MINIMAL, &["channel.default.discard_after_ms=-5"]).unwrap_err();
        assert!(
            err.starts_with("scenarios/x.toml: channel.default.discard_after_ms = -5: must be"),
            "{err}"
        );
    }

    #[test]
    fn schedules_go_in_frame_order_within_the_run_with_fields_in_range() {
        let ok = parse(
            MINIMAL,
            &[
                "channel.links.rsu.schedule=[{ from_frame = 1, rate_mbps = 6.0 }, { from_frame = 3, rate_mbps = 27.0 }]",
                "channel.schedule=[{ from_frame = 2, shared_medium_mbps = 10.0 }]",
            ],
        );
        assert!(ok.is_ok(), "{ok:?}");
        let err = |sets: &[&str]| parse(MINIMAL, sets).unwrap_err();
        let e = err(&["channel.links.rsu.schedule=[{ from_frame = 3 }, { from_frame = 2 }]"]);
        assert!(
            e.contains("channel.links.rsu.schedule[1].from_frame = 2: must come after"),
            "{e}"
        );
        let e = err(&["channel.default.schedule=[{ from_frame = 5 }]"]);
        assert!(
            e.contains("channel.default.schedule[0].from_frame = 5: must be a frame of the run"),
            "{e}"
        );
        let e = err(&["channel.default.schedule=[{ from_frame = 1, rate_mbps = -1.0 }]"]);
        assert!(e.contains("channel.default.schedule[0].rate_mbps"), "{e}");
        let e = err(&["channel.schedule=[{ from_frame = 1, shared_medium_mbps = 0.0 }]"]);
        assert!(e.contains("channel.schedule[0].shared_medium_mbps"), "{e}");
    }

    #[test]
    fn staleness_is_zero_or_more_milliseconds() {
        let default = parse(MINIMAL, &[]).unwrap().model;
        assert_eq!((default.max_staleness_ms, default.staleness_ms()), (None, 0.0));
        assert_eq!(
            default.realtime_staleness_ms(100.0),
            200.0,
            "realtime: two frame periods"
        );
        let given = parse(MINIMAL, &["model.max_staleness_ms=300"]).unwrap().model;
        assert_eq!(
            (given.staleness_ms(), given.realtime_staleness_ms(100.0)),
            (300.0, 300.0)
        );
        assert_eq!(
            default.realtime_staleness_ms(20_000.0),
            10_000.0,
            "at most what validation takes"
        );
        let early = parse(MINIMAL, &["model.detector=early"]).unwrap().model;
        assert_eq!(
            early.realtime_staleness_ms(100.0),
            0.0,
            "stale raw points cost early fusion"
        );
        let never = parse(MINIMAL, &["model.max_staleness_ms=0"]).unwrap().model;
        assert_eq!(never.realtime_staleness_ms(100.0), 0.0, "0 is never, in realtime too");
        let e = parse(MINIMAL, &["model.max_staleness_ms=-1"]).unwrap_err();
        assert!(e.contains("model.max_staleness_ms = -1: must be 0..=10000"), "{e}");
    }

    #[test]
    fn the_fusion_reserve_is_automatic_unless_given_in_milliseconds() {
        assert_eq!(parse(MINIMAL, &[]).unwrap().compute.fusion_reserve_ms, None);
        let given = parse(MINIMAL, &["compute.fusion_reserve_ms=30"]).unwrap();
        assert_eq!(given.compute.fusion_reserve_ms, Some(30.0));
        let e = parse(MINIMAL, &["compute.fusion_reserve_ms=-1"]).unwrap_err();
        assert!(e.contains("compute.fusion_reserve_ms = -1: must be 0..=60000"), "{e}");
    }

    #[test]
    fn confidence_selection_takes_one_rule_on_an_arch_that_shares_bev_features() {
        let ok = parse(
            MINIMAL,
            &[
                "model.detector=ptp",
                "model.select=confidence",
                "model.select_fraction=0.25",
            ],
        )
        .unwrap();
        assert_eq!(
            (ok.model.select, ok.model.select_fraction),
            (Select::Confidence, Some(0.25))
        );
        let b = parse(
            MINIMAL,
            &[
                "model.detector=prgaf",
                "model.select=confidence",
                "model.budget_bytes=20000",
            ],
        )
        .unwrap();
        assert_eq!(b.model.budget_bytes, Some(BudgetBytes::Bytes(20000)));
        assert!(!b.model.budget_is_auto());
        let auto = parse(
            MINIMAL,
            &[
                "model.detector=ptp",
                "model.select=confidence",
                "model.budget_bytes=\"auto\"",
            ],
        )
        .unwrap();
        assert!(auto.model.budget_is_auto());
        for bad in ["-5", "\"lots\"", "1.5"] {
            let e = parse(MINIMAL, &[&format!("model.budget_bytes={bad}")]).unwrap_err();
            assert!(
                e.contains("model.budget_bytes") && e.contains("a whole number of bytes >= 1 or \"auto\""),
                "{bad}: {e}"
            );
        }
        assert_eq!(
            parse(MINIMAL, &["model.budget_bytes=\"auto\""]).unwrap_err(),
            "scenarios/x.toml: model.budget_bytes = \"auto\": needs model.select = \"confidence\" (set by --set)"
        );
        let cases: [(&[&str], &str); 6] = [
            (
                &[
                    "model.detector=late",
                    "model.select=confidence",
                    "model.select_fraction=0.5",
                ],
                "model.select = confidence: selects BEV feature cells",
            ),
            (
                &["model.detector=ptp", "model.select_fraction=0.5"],
                "model.select_fraction = 0.5: needs model.select = \"confidence\"",
            ),
            (&["model.detector=ptp", "model.select=confidence"], "exactly one of"),
            (
                &[
                    "model.detector=ptp",
                    "model.select=confidence",
                    "model.select_fraction=0.5",
                    "model.select_threshold=0.3",
                ],
                "exactly one of",
            ),
            (
                &[
                    "model.detector=ptp",
                    "model.select=confidence",
                    "model.select_fraction=0",
                ],
                "model.select_fraction = 0",
            ),
            (
                &[
                    "model.detector=ptp",
                    "model.select=confidence",
                    "model.select_fraction=0.5",
                    "model.select_smoothing_cells=2",
                ],
                "applies to model.select_threshold",
            ),
        ];
        for (sets, want) in cases {
            let e = parse(MINIMAL, sets).unwrap_err();
            assert!(e.contains(want), "{sets:?}: {e}");
        }
    }

    #[test]
    fn auto_codecs_are_lossy_stages_the_auto_budget_picks_on_links_without_their_own() {
        let auto = [
            "model.detector=ptp",
            "model.select=confidence",
            "model.budget_bytes=\"auto\"",
        ];
        let with = |extra: &[&str]| -> Vec<String> { auto.iter().chain(extra).map(|s| s.to_string()).collect() };
        let ok = parse(
            MINIMAL,
            &with(&[
                r#"model.auto_codecs=["int8", "f16"]"#,
                r#"channel.default.codec=["lz4"]"#,
            ])
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>(),
        )
        .unwrap();
        assert_eq!(ok.model.auto_codecs, vec![CodecId::Int8, CodecId::F16]);
        // The camera share: with the auto budget only, in (0, 1].
        fn strs(v: &[String]) -> Vec<&str> {
            v.iter().map(String::as_str).collect()
        }
        // On an arch that shares camera features.
        let coscoco = |extra: &[&str]| -> Vec<String> {
            let mut v = with(extra);
            v[0] = "model.detector=coscoco".to_string();
            v
        };
        let share = parse(MINIMAL, &strs(&coscoco(&["model.camera_share_max=0.5"]))).unwrap();
        assert_eq!(share.model.camera_share_max, Some(0.5));
        let share_cases: [(Vec<String>, &str); 3] = [
            (
                vec![
                    "model.detector=coscoco".to_string(),
                    "model.camera_share_max=0.5".to_string(),
                ],
                "needs model.budget_bytes = \"auto\"",
            ),
            (coscoco(&["model.camera_share_max=1.5"]), "in (0, 1]"),
            (
                with(&["model.camera_share_max=0.5"]),
                "which model.detector = \"ptp\" does not share",
            ),
        ];
        for (sets, want) in share_cases {
            let e = parse(MINIMAL, &strs(&sets)).unwrap_err();
            assert!(
                e.contains("model.camera_share_max") && e.contains(want),
                "{sets:?}: {e}"
            );
        }
        let cases: [(Vec<String>, &str); 5] = [
            (
                vec![
                    r#"model.auto_codecs=["int8"]"#.to_string(),
                    "model.detector=ptp".to_string(),
                ],
                "model.auto_codecs = [\"int8\"]: needs model.budget_bytes = \"auto\"",
            ),
            (with(&[r#"model.auto_codecs=["lz4"]"#]), "`lz4` is lossless"),
            (with(&[r#"model.auto_codecs=["int8", "int8"]"#]), "names a stage twice"),
            (
                with(&[
                    r#"model.auto_codecs=["int8"]"#,
                    r#"channel.default.codec=["f16", "lz4"]"#,
                ]),
                "channel.links.rsu.codec = [\"f16\", \"lz4\"]: with model.auto_codecs the sender picks the lossy stage each frame; drop `f16`",
            ),
            (
                with(&[
                    r#"model.auto_codecs=["int8"]"#,
                    r#"channel.default.codec=["lz4", "zlib", "lz4", "zlib"]"#,
                ]),
                "with model.auto_codecs at most 3 stages",
            ),
        ];
        for (sets, want) in cases {
            let sets: Vec<&str> = sets.iter().map(String::as_str).collect();
            let e = parse(MINIMAL, &sets).unwrap_err();
            assert!(e.contains(want), "{sets:?}: {e}");
        }
    }

    #[test]
    fn box_extrapolation_is_for_stale_late_fusion_only() {
        let late = [
            "model.detector=late",
            "model.max_staleness_ms=300",
            "model.box_extrapolation=false",
        ];
        assert_eq!(parse(MINIMAL, &late).unwrap().model.box_extrapolation, Some(false));
        let e = parse(MINIMAL, &["model.detector=early", "model.box_extrapolation=true"]).unwrap_err();
        assert!(
            e.contains("model.box_extrapolation") && e.contains("only late fusion"),
            "{e}"
        );
        let never = [
            "model.detector=late",
            "model.max_staleness_ms=0",
            "model.box_extrapolation=true",
        ];
        let e = parse(MINIMAL, &never).unwrap_err();
        assert!(e.contains("model.max_staleness_ms > 0"), "{e}");
        let e = parse(
            MINIMAL,
            &["model.max_staleness_ms=0", "model.stale_pose_compensation=false"],
        )
        .unwrap_err();
        assert!(
            e.contains("model.stale_pose_compensation") && e.contains("model.max_staleness_ms > 0"),
            "{e}"
        );
        // Left out, the staleness is the time mode's (`v2x run` checks it).
        let unset = ["model.detector=late", "model.box_extrapolation=true"];
        assert_eq!(parse(MINIMAL, &unset).unwrap().model.box_extrapolation, Some(true));
    }

    #[test]
    fn an_agent_has_at_most_the_cameras_a_header_can_describe() {
        let cams = |n: usize| {
            let list: Vec<String> = (0..n)
                .map(|k| format!(r#"{{ name = "c{k}", mount = {{ z = 1.6, yaw_deg = {} }}, width = 64, height = 48, hfov_deg = 90.0 }}"#, k * 40))
                .collect();
            format!("agents[0].cameras=[{}]", list.join(", "))
        };
        assert!(
            parse(MINIMAL, &[&cams(7)]).is_ok(),
            "{:?}",
            parse(MINIMAL, &[&cams(7)]).err()
        );
        let err = parse(MINIMAL, &[&cams(8)]).unwrap_err();
        assert!(
            err.contains("agents[0].cameras = 8: must hold at most 7 cameras"),
            "{err}"
        );
    }

    #[test]
    fn what_agents_share_follows_the_detector_and_must_cover_it() {
        use super::{DetectorArch, PayloadKind};
        // Left out, the payloads are what the detector needs.
        let s = parse(MINIMAL, &["model.detector=coscoco"]).unwrap();
        assert_eq!(s.model.detector, DetectorArch::Coscoco);
        assert_eq!(
            s.model.shared(),
            vec![PayloadKind::BevFeatures, PayloadKind::CameraFeatures]
        );
        assert_eq!(
            parse(MINIMAL, &["model.detector=late"]).unwrap().model.shared(),
            vec![PayloadKind::Boxes]
        );
        assert_eq!(parse(MINIMAL, &[]).unwrap().model.shared(), vec![PayloadKind::LidarBev]);
        // Written out, they must cover it.
        let err = parse(MINIMAL, &["model.detector=ptp", r#"model.share=["raw_points"]"#]).unwrap_err();
        assert!(
            err.contains("model.detector = ptp") && err.contains("needs \"bev_features\""),
            "{err}"
        );
        // A model-made payload without the model that makes it.
        let err = parse(
            MINIMAL,
            &["model.detector=early", r#"model.share=["raw_points", "boxes"]"#],
        )
        .unwrap_err();
        assert!(
            err.contains("model.share = boxes") && err.contains("\"early\" does not use it"),
            "{err}"
        );
        // The autoencoder codec compresses learned features only.
        let err = parse(
            MINIMAL,
            &[r#"channel.links.rsu.codec=["autoencoder"]"#, "model.detector=early"],
        )
        .unwrap_err();
        assert!(err.contains("channel.links.rsu.codec = autoencoder"), "{err}");
        assert!(
            parse(
                MINIMAL,
                &[
                    r#"channel.links.rsu.codec=["autoencoder", "lz4"]"#,
                    "model.detector=ptp"
                ]
            )
            .is_ok()
        );
    }

    #[test]
    fn a_fallback_adds_the_egos_points_and_only_stands_in_for_learned_coop_detectors() {
        use super::PayloadKind;
        let s = parse(MINIMAL, &["model.detector=ptp", r#"model.fallback="single_lidar""#]).unwrap();
        let ego = s.ego_index();
        let partner = (ego + 1) % s.agents.len();
        assert_eq!(s.shared_by(ego), vec![PayloadKind::BevFeatures, PayloadKind::RawPoints]);
        assert_eq!(s.shared_by(partner), vec![PayloadKind::BevFeatures]);
        // Without a fallback every agent sends the same.
        let plain = parse(MINIMAL, &["model.detector=ptp"]).unwrap();
        assert_eq!(plain.shared_by(ego), plain.shared_by(partner));
        let err = parse(MINIMAL, &["model.detector=ptp", r#"model.fallback="early""#]).unwrap_err();
        assert!(
            err.contains("model.fallback = early") && err.contains("only single_lidar"),
            "{err}"
        );
        let err = parse(MINIMAL, &["model.detector=late", r#"model.fallback="single_lidar""#]).unwrap_err();
        assert!(
            err.contains("model.fallback = single_lidar") && err.contains("model.detector = \"late\""),
            "{err}"
        );
        assert!(parse(MINIMAL, &["model.detector=early", r#"model.fallback="single_lidar""#]).is_ok());
        assert!(err.contains("(set model.fallback=none)"), "{err}");
        // "none" turns a fallback off: late fusion then validates, and the
        // resolved scenario has no fallback at all.
        let off = parse(
            MINIMAL,
            &[
                "model.detector=late",
                r#"model.fallback="single_lidar""#,
                "model.fallback=none",
            ],
        )
        .unwrap();
        assert_eq!(off.model.fallback, None);
        assert_eq!(off.shared_by(ego), off.shared_by(partner));
    }
}
