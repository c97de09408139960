//! The cooperative architectures on real simulator frames (tiny profile):
//! which sensor mixes each one uses, refuses or ignores, fixed output
//! shapes for 1..7 agents, gradients into every new part, and
//! initialisation from single-agent weights.

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use perception::architectures::{CoopArch, CoopDetector};
use perception::augment::Augment;
use perception::config::ModelConfig;
use perception::coop_input::{InputSpec, Modality, SensorMix, agent_inputs};
use perception::rg_attn::PositionalEncoding;
use perception::sample::{Sample, capture_sample};
use std::sync::OnceLock;

fn sample() -> &'static Sample {
    static S: OnceLock<Sample> = OnceLock::new();
    S.get_or_init(|| {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let sc = sim::scenario::load(&root.join("scenarios/dair_like.toml"), &[]).unwrap();
        let sim = sim::capture::Simulator::new(&sc);
        capture_sample(&sim, 30, true)
    })
}

fn model(arch: CoopArch) -> (VarMap, CoopDetector) {
    let vars = VarMap::new();
    let m = CoopDetector::new(
        &ModelConfig::tiny(),
        arch,
        PositionalEncoding::Learnable,
        VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu),
    )
    .unwrap();
    perception::init::seeded_init(&vars, 3).unwrap();
    (vars, m)
}

fn inputs(s: &Sample, mix: &str, labels: bool) -> Vec<perception::coop_input::AgentInput> {
    agent_inputs(
        s,
        &InputSpec {
            mix: SensorMix::parse(mix).unwrap(),
            augment: Augment::IDENTITY,
            camera: &ModelConfig::tiny().camera,
            labels,
        },
        &Device::Cpu,
    )
    .unwrap()
}

fn cls(m: &CoopDetector, s: &Sample, mix: &str) -> Tensor {
    m.forward(&[inputs(s, mix, false)], false, None).unwrap().head.cls
}

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

#[test]
fn each_arch_uses_exactly_the_sensors_the_paper_gives_it() {
    let s = sample();
    // The RSU must be within reach of the ego's tiny grid for fusion to matter.
    for arch in CoopArch::ALL {
        let (_, m) = model(arch);
        let lc = cls(&m, s, "LC");
        let lc_c = cls(&m, s, "LC+C");
        let lc_l = cls(&m, s, "LC+L");
        let lc_lc = cls(&m, s, "LC+LC");
        let l = cls(&m, s, "L");
        match arch {
            CoopArch::SingleLc => {
                // No cooperation: other agents change nothing, cameras do.
                assert_eq!(max_diff(&lc, &lc_lc), 0.0);
                assert!(max_diff(&lc, &l) > 0.0);
            }
            CoopArch::PyramidLidar => {
                // Cameras are ignored; the other LiDAR is fused.
                assert_eq!(max_diff(&lc_lc, &lc_l), 0.0);
                assert_eq!(max_diff(&lc, &l), 0.0);
                assert!(max_diff(&lc, &lc_l) > 0.0);
            }
            CoopArch::Ptp | CoopArch::Prgaf => {
                // Camera-only agents are excluded; a LiDAR agent's cameras paint its BEV.
                assert_eq!(max_diff(&lc, &lc_c), 0.0, "{}", arch.name());
                assert!(max_diff(&lc_l, &lc_lc) > 0.0, "{}", arch.name());
                assert!(max_diff(&lc, &l) > 0.0, "{}", arch.name());
            }
            CoopArch::CosCoco => {
                // Camera-only agents colour the fused sketch.
                assert!(max_diff(&lc, &lc_c) > 0.0);
                assert!(max_diff(&lc_l, &lc_lc) > 0.0);
            }
        }
        // Without any LiDAR the arch refuses with a message naming itself.
        let c_only = inputs(s, "C+C", false);
        let err = m.check(&c_only).unwrap_err();
        assert!(err.contains(arch.name()) && err.contains("LiDAR"), "{err}");
        assert!(m.forward(&[c_only], false, None).is_err());
    }
}

#[test]
fn output_shapes_do_not_depend_on_the_number_of_agents() {
    let base = sample();
    let want = {
        let (_, m) = model(CoopArch::Ptp);
        cls(&m, base, "LC").dims().to_vec()
    };
    for n in [1usize, 4, 7] {
        // Copies of the RSU at shifted positions make up the extra agents.
        let mut s = base.clone();
        let rsu = s.agents.iter().find(|a| !a.ego).unwrap().clone();
        s.agents.retain(|a| a.ego);
        for k in 1..n {
            let mut a = rsu.clone();
            a.name = format!("rsu{k}");
            a.pose[0] += 3.0 * k as f64;
            a.pose[3] += 0.2 * k as f64;
            s.agents.push(a);
        }
        for arch in [
            CoopArch::PyramidLidar,
            CoopArch::Ptp,
            CoopArch::CosCoco,
            CoopArch::Prgaf,
        ] {
            let (_, m) = model(arch);
            let out = m.forward(&[inputs(&s, "LC+LC", false)], false, None).unwrap();
            assert_eq!(out.head.cls.dims(), want.as_slice(), "{} with {n} agents", arch.name());
            assert_eq!(out.occupancy[0].len(), n, "{} occupancy maps", arch.name());
        }
    }
}

#[test]
fn gradients_reach_rg_attn_fusion_occupancy_and_the_camera_encoder() {
    let s = sample();
    for arch in [CoopArch::Ptp, CoopArch::CosCoco, CoopArch::Prgaf, CoopArch::SingleLc] {
        let (vars, m) = model(arch);
        let gt: Vec<_> = s.agents[s.ego()]
            .gt
            .iter()
            .filter(|g| g.evaluable)
            .map(|g| g.bbox)
            .collect();
        let mut drop = perception::rg_attn::seeded_dropout(0.1, 5, &Device::Cpu);
        let (loss, parts) = m.loss(&[inputs(s, "LC+LC", true)], &[gt], Some(&mut drop)).unwrap();
        assert!(loss.to_scalar::<f32>().unwrap().is_finite());
        assert!(parts.column > 0.0, "{}: the column head is trained", arch.name());
        if arch.cooperative() {
            assert!(parts.occupancy > 0.0, "{}", arch.name());
        }
        let grads = loss.backward().unwrap();
        let data = vars.data().lock().unwrap();
        for prefix in [
            "rg",
            "camera.",
            "fusion.occ",
            "fusion.shrink",
            "backbone.level0",
            "pfn.",
        ] {
            if !arch.cooperative() && prefix.starts_with("fusion") {
                continue;
            }
            let hits: Vec<&String> = data
                .keys()
                .filter(|n| n.starts_with(prefix) && !n.ends_with("running_mean") && !n.ends_with("running_var"))
                .collect();
            assert!(!hits.is_empty(), "{}: no variables under {prefix}", arch.name());
            for n in hits {
                let g = grads.get(data[n].as_tensor());
                assert!(g.is_some(), "{}: no gradient for {n}", arch.name());
            }
        }
    }
}

#[test]
fn single_lidar_weights_initialise_the_encoder_neck_and_head() {
    let dir = std::env::temp_dir().join(format!("v2x-arch-init-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = ModelConfig::tiny();
    let svars = VarMap::new();
    let det = perception::detector::LidarDetector::new(&cfg, VarBuilder::from_varmap(&svars, DType::F32, &Device::Cpu))
        .unwrap();
    perception::init::seeded_init(&svars, 99).unwrap();
    let path = dir.join("single.safetensors");
    perception::weights::save(
        &svars,
        &Default::default(),
        &perception::train::metadata("single_lidar", &det, 0),
        &path,
    )
    .unwrap();
    let (vars, m) = model(CoopArch::Ptp);
    let n = perception::coop_train::init_from_single_lidar(&m, &vars, &path).unwrap();
    let data = vars.data().lock().unwrap();
    let sdata = svars.data().lock().unwrap();
    let expected = data.keys().filter(|k| m.single_lidar_name(k).is_some()).count();
    assert_eq!(n, expected);
    for (mine, theirs) in [
        ("head.cls.weight", "head.cls.weight"),
        ("fusion.up1.deconv.weight", "backbone.up1.deconv.weight"),
    ] {
        assert_eq!(
            max_diff(data[mine].as_tensor(), sdata[theirs].as_tensor()),
            0.0,
            "{mine} <- {theirs}"
        );
    }
    drop(data);
    // A file of another arch is refused by name.
    let other = dir.join("other.safetensors");
    perception::weights::save(
        &vars,
        &Default::default(),
        &perception::coop_train::coop_metadata(&m, 0),
        &other,
    )
    .unwrap();
    let err = perception::coop_train::init_from_single_lidar(&m, &vars, &other)
        .unwrap_err()
        .to_string();
    assert!(err.contains("other.safetensors") && err.contains("ptp"), "{err}");
    // Round trip through load().
    let (back, _) = perception::coop_train::load(&other, CoopArch::Ptp).unwrap();
    assert_eq!(back.pe, PositionalEncoding::Learnable);
    assert!(perception::coop_train::load(&other, CoopArch::Prgaf).is_err());
    assert_eq!(
        back.fusion_temperature(),
        Some(perception::pyramid::DEFAULT_TEMPERATURE)
    );
    // A non-default fusion temperature survives the round trip.
    let sharp = dir.join("sharp.safetensors");
    let m10 = m.clone().with_fusion_temperature(10.0);
    let meta = perception::coop_train::coop_metadata(&m10, 0);
    assert_eq!(meta.get("fusion_temperature").map(String::as_str), Some("10"));
    perception::weights::save(&vars, &Default::default(), &meta, &sharp).unwrap();
    let (back10, _) = perception::coop_train::load(&sharp, CoopArch::Ptp).unwrap();
    assert_eq!(back10.fusion_temperature(), Some(10.0));
    // The fidelity fixes are recorded: new files place camera columns on the
    // encoder's receptive fields and decode linearly; a file written before
    // (no keys) keeps the old behaviour it was trained with.
    use perception::autoencoder::DecoderOutput;
    use perception::camera::ColumnRule;
    assert_eq!(back.camera_columns, ColumnRule::ReceptiveField);
    let coded = m
        .clone()
        .with_codec(
            4,
            DecoderOutput::Linear,
            VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu),
        )
        .unwrap();
    let mut meta = perception::coop_train::coop_metadata(&coded, 0);
    assert_eq!(meta.get("camera_columns").map(String::as_str), Some("receptive_field"));
    assert_eq!(meta.get("codec_decoder").map(String::as_str), Some("linear"));
    let new_file = dir.join("coded.safetensors");
    perception::weights::save(&vars, &Default::default(), &meta, &new_file).unwrap();
    let (new_back, _) = perception::coop_train::load(&new_file, CoopArch::Ptp).unwrap();
    assert_eq!(new_back.codec.as_ref().map(|c| c.output), Some(DecoderOutput::Linear));
    meta.remove("camera_columns");
    meta.remove("codec_decoder");
    let old_file = dir.join("old.safetensors");
    perception::weights::save(&vars, &Default::default(), &meta, &old_file).unwrap();
    let (old_back, _) = perception::coop_train::load(&old_file, CoopArch::Ptp).unwrap();
    assert_eq!(old_back.camera_columns, ColumnRule::ImageSpan);
    assert_eq!(old_back.codec.as_ref().map(|c| c.output), Some(DecoderOutput::Relu));
    // A run resumed from such a checkpoint continues with its behaviours.
    let fid = perception::coop_train::Fidelity::of(&perception::weights::read(&old_file).unwrap(), &old_file).unwrap();
    let mut resumed = coded.clone();
    fid.apply(&mut resumed);
    assert_eq!(resumed.camera_columns, ColumnRule::ImageSpan);
    assert_eq!(resumed.codec.as_ref().map(|c| c.output), Some(DecoderOutput::Relu));
    meta.insert("camera_columns".into(), "sideways".into());
    perception::weights::save(&vars, &Default::default(), &meta, &old_file).unwrap();
    let Err(err) = perception::coop_train::load(&old_file, CoopArch::Ptp) else {
        panic!("an unknown camera_columns value loads");
    };
    let err = err.to_string();
    assert!(err.contains("old.safetensors") && err.contains("sideways"), "{err}");
    // init_from: a single_lidar file sets the encoder only, a same-arch file every tensor.
    use perception::coop_train::{InitSource, init_from};
    let (fresh_vars, mut fresh) = model(CoopArch::Ptp);
    perception::init::seeded_init(&fresh_vars, 5).unwrap();
    assert_eq!(
        init_from(&mut fresh, &fresh_vars, &path).unwrap(),
        (expected, InitSource::SingleLidar)
    );
    let (n_all, src) = init_from(&mut fresh, &fresh_vars, &other).unwrap();
    assert_eq!(src, InitSource::SameArch);
    let (a, b) = (fresh_vars.data().lock().unwrap(), vars.data().lock().unwrap());
    assert_eq!(n_all, a.len());
    for (name, v) in a.iter() {
        assert_eq!(max_diff(v.as_tensor(), b[name].as_tensor()), 0.0, "{name}");
    }
    drop((a, b));
    let (cvars, mut coscoco) = model(CoopArch::CosCoco);
    let err = init_from(&mut coscoco, &cvars, &other).unwrap_err().to_string();
    assert!(err.contains("other.safetensors") && err.contains("coscoco"), "{err}");
    let _ = Modality::LC;
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_detection_loss_reaches_the_codec_through_a_frozen_base() {
    // The frozen base runs its inference path (batch norm folded, the fused
    // convolution): the head's output must still carry gradient back to
    // every codec variable, not only the reconstruction error.
    let s = sample();
    let (vars, m) = model(CoopArch::Ptp);
    let mut m = m
        .with_codec(
            8,
            perception::autoencoder::DecoderOutput::Linear,
            VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu),
        )
        .unwrap();
    perception::init::seeded_init(&vars, 4).unwrap();
    m.frozen_base = true;
    let out = m.forward(&[inputs(s, "LC+LC", false)], true, None).unwrap();
    let grads = out.head.cls.sum_all().unwrap().backward().unwrap();
    let data = vars.data().lock().unwrap();
    let codec: Vec<&String> = data
        .keys()
        .filter(|n| n.starts_with("codec.") && !n.ends_with("running_mean") && !n.ends_with("running_var"))
        .collect();
    assert!(!codec.is_empty());
    for n in codec {
        let g = grads.get(data[n].as_tensor());
        let size = g.map(|g| g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap());
        assert!(
            size.is_some_and(|v| v > 0.0),
            "{n}: the detection output does not reach it ({size:?})"
        );
    }
}

fn tiny_dataset(
    dir: &std::path::Path,
    split: perception::dataset::Split,
    samples: usize,
) -> perception::dataset::Dataset {
    tiny_dataset_delayed(dir, split, samples, 2, 0)
}

fn tiny_dataset_delayed(
    dir: &std::path::Path,
    split: perception::dataset::Split,
    samples: usize,
    per_world: usize,
    delayed_partners: u64,
) -> perception::dataset::Dataset {
    let file = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/dair_like.toml");
    let sc = sim::scenario::load(&file, &[]).unwrap();
    let spec = perception::dataset::BuildSpec {
        split,
        samples,
        per_world,
        images: true,
        delayed_partners,
    };
    perception::dataset::build(&sc, "dair_like", &spec, dir, |_, _| {}).unwrap();
    perception::dataset::Dataset::open(dir).unwrap()
}

#[test]
fn coop_training_runs_and_codec_training_changes_only_the_codec() {
    use perception::dataset::Split;
    let tmp = tempfile::tempdir().unwrap();
    let train = tiny_dataset(&tmp.path().join("train"), Split::Train, 2);
    let val = tiny_dataset(&tmp.path().join("val"), Split::Val, 1);
    let spec = perception::train::TrainSpec {
        steps: 2,
        batch: 1,
        val_every: 0,
        val_samples: 1,
        checkpoint_every: 0,
        ..Default::default()
    };
    let (vars, m) = model(CoopArch::Ptp);
    let base = tmp.path().join("ptp.safetensors");
    let mut losses = Vec::new();
    perception::coop_train::train_coop(&m, &vars, &train, &val, &spec, &base, None, |e| {
        if let perception::train::TrainEvent::Step { loss, aux, .. } = e {
            losses.push(*loss);
            assert!(aux.iter().any(|(k, v)| *k == "occupancy" && *v > 0.0), "{aux:?}");
        }
    })
    .unwrap();
    assert_eq!(losses.len(), 2);
    assert!(losses.iter().all(|l| l.is_finite()));
    // The codec on top: the base must come out bit-for-bit unchanged.
    let (cm, cvars) = perception::coop_train::with_new_codec(&base, CoopArch::Ptp, 8, 1).unwrap();
    assert!(cm.frozen_base);
    let before: std::collections::HashMap<String, Vec<f32>> = cvars
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(n, v)| (n.clone(), v.as_tensor().flatten_all().unwrap().to_vec1().unwrap()))
        .collect();
    let out = tmp.path().join("ptp_ae8.safetensors");
    perception::coop_train::train_coop(&cm, &cvars, &train, &val, &spec, &out, None, |e| {
        if let perception::train::TrainEvent::Step { aux, .. } = e {
            assert!(aux.iter().any(|(k, v)| *k == "codec_mse" && *v > 0.0), "{aux:?}");
        }
    })
    .unwrap();
    let after = perception::weights::read(&out).unwrap();
    let mut codec_changed = false;
    for (name, t) in &after.tensors {
        let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        if name.starts_with("codec.") {
            codec_changed |= v != before[name];
        } else {
            assert_eq!(v, before[name], "{name} moved while the base was frozen");
        }
    }
    assert!(codec_changed, "the codec did not learn");
    let (loaded, _) = perception::coop_train::load(&out, CoopArch::Ptp).unwrap();
    assert_eq!(loaded.codec.as_ref().map(|c| c.ratio), Some(8));
}

#[test]
fn training_with_delayed_partners_teaches_the_delay_rates_and_the_files_keep_them() {
    use perception::dataset::Split;
    let tmp = tempfile::tempdir().unwrap();
    // per_world 2: frames 0 and 50 of each world; frame 50 has a delayed capture.
    let train = tiny_dataset_delayed(&tmp.path().join("train"), Split::Train, 2, 2, 3);
    // per_world 1: frame 0 only, so no sample holds an older capture.
    let first_frames = tiny_dataset_delayed(&tmp.path().join("first"), Split::Train, 1, 1, 3);
    assert!(first_frames.has_delayed_partners());
    assert_eq!(first_frames.delayed_count(), 0);
    assert_eq!(train.delayed_count(), 1);
    let val = tiny_dataset(&tmp.path().join("val"), Split::Val, 1);
    let spec = perception::train::TrainSpec {
        steps: 3,
        batch: 2,
        val_every: 0,
        val_samples: 1,
        checkpoint_every: 0,
        stale_fraction: 1.0,
        ..Default::default()
    };
    let (vars, m) = model(CoopArch::PyramidLidar);
    // Without a delay-aware fusion, or without delayed captures: refused.
    let out = tmp.path().join("pl.safetensors");
    let err = perception::coop_train::train_coop(&m, &vars, &train, &val, &spec, &out, None, |_| {})
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("delay-aware"), "{err}");
    let m = m
        .with_delay_awareness(VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu))
        .unwrap();
    let err = perception::coop_train::train_coop(&m, &vars, &val, &val, &spec, &out, None, |_| {})
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("delayed partners"), "{err}");
    let err = perception::coop_train::train_coop(&m, &vars, &first_frames, &val, &spec, &out, None, |_| {})
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("no sample holds an older capture"), "{err}");
    let levels = m.cfg.levels.len();
    let start = m.stale_rates().unwrap();
    assert_eq!(start.len(), levels);
    assert!(
        start.iter().all(|r| (r - std::f64::consts::LN_2).abs() < 1e-6),
        "{start:?}"
    );
    perception::coop_train::train_coop(&m, &vars, &train, &val, &spec, &out, None, |_| {}).unwrap();
    let file = perception::weights::read(&out).unwrap();
    assert_eq!(
        file.metadata.get(CoopDetector::DELAY_METADATA_KEY).map(String::as_str),
        Some(perception::coop_train::DELAY_AWARE)
    );
    let (loaded, _) = perception::coop_train::load(&out, CoopArch::PyramidLidar).unwrap();
    assert!(loaded.delay_aware());
    let rates = loaded.stale_rates().unwrap();
    assert_eq!(rates.len(), levels);
    assert!(
        rates.iter().any(|r| (r - std::f64::consts::LN_2).abs() > 1e-6),
        "the rates learned from the stale samples: {rates:?}"
    );
    // A model trained before delay awareness loads without it.
    let old = tmp.path().join("old.safetensors");
    let (vars, m) = model(CoopArch::PyramidLidar);
    perception::coop_train::train_coop(
        &m,
        &vars,
        &train,
        &val,
        &perception::train::TrainSpec {
            steps: 1,
            stale_fraction: 0.0,
            ..spec.clone()
        },
        &old,
        None,
        |_| {},
    )
    .unwrap();
    assert!(
        !perception::coop_train::load(&old, CoopArch::PyramidLidar)
            .unwrap()
            .0
            .delay_aware()
    );
    // A run resumes only into a model with the same staleness rates: the
    // delay-aware file into the plain model, and the plain file into a
    // delay-aware one, are refused by name.
    let no_stale = perception::train::TrainSpec {
        steps: 2,
        stale_fraction: 0.0,
        ..spec.clone()
    };
    let resumed = tmp.path().join("resumed.safetensors");
    let err = perception::coop_train::train_coop(&m, &vars, &train, &val, &no_stale, &resumed, Some(&out), |_| {})
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("fusion_staleness"), "{err}");
    let (vars, m) = model(CoopArch::PyramidLidar);
    let m = m
        .with_delay_awareness(VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu))
        .unwrap();
    let err = perception::coop_train::train_coop(&m, &vars, &train, &val, &spec, &resumed, Some(&old), |_| {})
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("fusion_staleness"), "{err}");
}

/// The inputs as a receiver has them after the channel: every agent's
/// [`CoopDetector::agent_features`] in place of its points and images (the
/// ego keeps its raw points for single_lc), `through` applied to every
/// partner's level-0 map.
fn as_received(
    m: &CoopDetector,
    raw: &[perception::coop_input::AgentInput],
    through: impl Fn(&Tensor) -> Tensor,
) -> Vec<perception::coop_input::AgentInput> {
    raw.iter()
        .map(|a| {
            let f = m.agent_features(a).unwrap();
            let mut r = a.clone();
            r.level0 = f.level0.map(|t| if a.is_ego { t } else { through(&t) });
            if r.level0.is_some() {
                r.points = None;
            }
            if f.cameras.is_empty() {
                if m.arch != CoopArch::Ptp {
                    // Nothing of the cameras crosses the channel.
                    r.cameras.clear();
                }
            } else {
                assert_eq!(f.cameras.len(), a.cameras.len());
                for (c, t) in r.cameras.iter_mut().zip(f.cameras) {
                    c.image = None;
                    c.features = Some(t);
                }
            }
            if m.arch == CoopArch::Ptp {
                // ptp paints at the sender: its cameras never travel.
                r.cameras.clear();
            }
            r
        })
        .collect()
}

#[test]
fn detecting_from_what_agents_send_equals_detecting_from_raw_inputs() {
    let s = sample();
    for arch in CoopArch::ALL {
        let (_, m) = model(arch);
        for mix in ["LC+LC", "LC+C", "LC+L"] {
            let raw = inputs(s, mix, false);
            let direct = m.forward(std::slice::from_ref(&raw), false, None).unwrap().head.cls;
            let sent = as_received(&m, &raw, |t| t.clone());
            if arch.cooperative() {
                assert!(
                    sent.iter().all(|a| a.points.is_none()),
                    "{}: points travelled",
                    arch.name()
                );
            }
            let via = m.forward(&[sent], false, None).unwrap().head.cls;
            let d = max_diff(&direct, &via);
            assert!(d < 1e-4, "{} {mix}: {d}", arch.name());
        }
    }
    // With a codec: the receiver's decoded maps stand in for the model's own codec pass.
    let vars = VarMap::new();
    let vb = VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu);
    let m = CoopDetector::new(
        &ModelConfig::tiny(),
        CoopArch::Ptp,
        PositionalEncoding::Learnable,
        vb.clone(),
    )
    .unwrap()
    .with_codec(4, perception::autoencoder::DecoderOutput::Linear, vb)
    .unwrap();
    perception::init::seeded_init(&vars, 3).unwrap();
    let codec = m.codec.clone().unwrap();
    let raw = inputs(s, "LC+LC", false);
    let direct = m.forward(std::slice::from_ref(&raw), false, None).unwrap().head.cls;
    let sent = as_received(&m, &raw, |t| {
        codec.decode(&codec.encode(t, false).unwrap(), false).unwrap()
    });
    let via = m.forward(std::slice::from_ref(&sent), false, None).unwrap().head.cls;
    assert!(max_diff(&direct, &via) < 1e-4, "{}", max_diff(&direct, &via));
    // And the codec matters: the uncoded map gives another answer.
    let plain = m
        .forward(&[as_received(&m, &raw, |t| t.clone())], false, None)
        .unwrap()
        .head
        .cls;
    assert!(max_diff(&direct, &plain) > 1e-4);
}

#[test]
fn a_partner_selected_in_training_equals_the_sparse_map_a_receiver_scatters() {
    let s = sample();
    for arch in CoopArch::ALL.into_iter().filter(|a| a.cooperative()) {
        let (_, m) = model(arch);
        let raw = inputs(s, "LC+LC", false);
        let fraction = 0.1;
        let mut selected = raw.clone();
        for a in selected.iter_mut().filter(|a| !a.is_ego) {
            a.keep_fraction = Some(fraction);
        }
        let direct = m
            .forward(std::slice::from_ref(&selected), false, None)
            .unwrap()
            .head
            .cls;
        let dense = m.forward(std::slice::from_ref(&raw), false, None).unwrap().head.cls;
        // The sender's selection, scattered into an empty map as the receiver does.
        let sparse = |t: &Tensor| {
            let (_, c, h, w) = t.dims4().unwrap();
            let confidence = m.level0_confidence(t).unwrap();
            let keep = perception::selection::most_confident(
                &confidence,
                perception::selection::cells_of_fraction(fraction, h * w),
            );
            let values: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
            let mut out = vec![0f32; values.len()];
            for ch in 0..c {
                for &i in &keep {
                    out[ch * h * w + i as usize] = values[ch * h * w + i as usize];
                }
            }
            Tensor::from_vec(out, (1, c, h, w), &Device::Cpu).unwrap()
        };
        let via = m
            .forward(&[as_received(&m, &raw, sparse)], false, None)
            .unwrap()
            .head
            .cls;
        let d = max_diff(&direct, &via);
        assert!(d < 1e-4, "{}: {d}", arch.name());
        assert!(
            max_diff(&direct, &dense) > 1e-4,
            "{}: selection changed nothing",
            arch.name()
        );
    }
}

#[test]
fn the_heatmaps_are_the_heads_scores_per_anchor_channel() {
    use perception::heatmap::{class_heatmaps, lidar_counterpart};
    use perception::zoo::Model;
    let s = sample();
    let (_vars, m) = model(CoopArch::Ptp);
    let cfg = m.cfg.clone();
    let mix = SensorMix::parse("LC+LC").unwrap();
    let cls: Vec<f32> = m
        .forward(&[inputs(s, "LC+LC", false)], false, None)
        .unwrap()
        .head
        .cls
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let model = Model::Coop(Box::new(m));
    let h = class_heatmaps(&model, s, &mix).unwrap();
    let (rows, cols) = cfg.head_shape();
    assert_eq!((h.height, h.width, h.channels.len()), (rows, cols, 2));
    // Cell (r, c), anchor k is head output (r * W + c) * 2 + k, through a sigmoid.
    for (r, c, k) in [(0, 0, 0), (3, 5, 1), (rows - 1, cols - 1, 1)] {
        let want = 1.0 / (1.0 + (-cls[(r * cols + c) * 2 + k]).exp());
        assert!((h.channels[k][r * cols + c] - want).abs() < 1e-6, "({r}, {c}, {k})");
    }
    assert!(h.channels.iter().flatten().all(|v| (0.0..=1.0).contains(v)));
    assert_eq!(
        lidar_counterpart(sim::scenario::DetectorArch::Prgaf),
        Some(sim::scenario::DetectorArch::PyramidLidar)
    );
    assert_eq!(lidar_counterpart(sim::scenario::DetectorArch::PyramidLidar), None);
}
