//! Model-level tests: shapes of both profiles, gradients reaching every
//! parameter, a training smoke run, exact checkpoint resumption, the camera
//! encoder learning its auxiliary objective, strict weight loading, and
//! degenerate inputs.

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use perception::boxes::Box3;
use perception::config::ModelConfig;
use perception::dataset::{BuildSpec, Dataset, Split};
use perception::detector::LidarDetector;
use std::path::Path;

fn detector(cfg: &ModelConfig) -> (VarMap, LidarDetector) {
    let vars = VarMap::new();
    let det = LidarDetector::new(cfg, VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu)).unwrap();
    perception::init::seeded_init(&vars, 11).unwrap();
    (vars, det)
}

/// A synthetic scene: ground points plus a box-shaped cluster at `car`.
fn scene(car: &Box3, n_ground: usize) -> Vec<[f32; 4]> {
    let mut pts = Vec::new();
    for i in 0..n_ground {
        let x = -20.0 + 40.0 * ((i * 37 % 101) as f32 / 101.0);
        let y = -10.0 + 20.0 * ((i * 53 % 97) as f32 / 97.0);
        pts.push([x, y, 0.0, 0.2]);
    }
    for i in 0..200 {
        let u = (i % 20) as f64 / 19.0 - 0.5;
        let v = (i / 20) as f64 / 9.0;
        let (s, c) = car.yaw.sin_cos();
        let (lx, ly) = (u * car.l, -car.w / 2.0);
        pts.push([
            (car.x + c * lx - s * ly) as f32,
            (car.y + s * lx + c * ly) as f32,
            (v * car.h) as f32,
            0.6,
        ]);
    }
    pts
}

fn car() -> Box3 {
    Box3 {
        x: 6.0,
        y: 2.0,
        z: 0.75,
        l: 4.4,
        w: 1.8,
        h: 1.5,
        yaw: 0.3,
    }
}

#[test]
fn paper_profile_builds_and_runs_a_forward_pass_on_tiny_input() {
    let cfg = ModelConfig::paper();
    let (_, det) = detector(&cfg);
    let pts = scene(&car(), 50);
    let bev = det.bev(&[&pts], false).unwrap();
    assert_eq!(bev.dims(), &[1, 3 * 128, 128, 256]);
    let out = det.forward(&[&pts], false).unwrap();
    assert_eq!(out.cls.dims(), &[1, 128 * 256 * 2]);
    assert_eq!(out.reg.dims(), &[1, 128 * 256 * 2, 7]);
}

#[test]
fn gradients_reach_every_parameter() {
    let (vars, det) = detector(&ModelConfig::tiny());
    let pts = scene(&car(), 300);
    let (loss, parts) = det.loss(&[&pts, &pts], &[vec![car()], vec![car()]]).unwrap();
    assert!(parts.positives > 0);
    let grads = loss.backward().unwrap();
    for (name, var) in perception::train::trainable(&vars) {
        let g = grads
            .get(var.as_tensor())
            .unwrap_or_else(|| panic!("no gradient for {name}"));
        let n = g.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(n.is_finite() && n > 0.0, "{name}: gradient norm {n}");
    }
}

#[test]
fn training_smoke_loss_decreases() {
    let mut cfg = ModelConfig::tiny();
    cfg.score_threshold = 0.05;
    let (vars, det) = detector(&cfg);
    let mut opt = perception::optim::AdamW::new(perception::train::trainable(&vars), Default::default()).unwrap();
    let pts = scene(&car(), 300);
    let mut first = None;
    let mut last = 0.0;
    for _ in 0..25 {
        let (loss, _) = det.loss(&[&pts], &[vec![car()]]).unwrap();
        let v = loss.to_scalar::<f32>().unwrap();
        first.get_or_insert(v);
        last = v;
        let mut g = loss.backward().unwrap();
        perception::optim::clip_grad_norm(&opt, &mut g, 10.0).unwrap();
        opt.step(&g, 3e-3).unwrap();
    }
    let first = first.unwrap();
    assert!(last < 0.5 * first, "loss {first} -> {last}");
    // And the overfitted detector finds the car.
    let dets = det.detect(&[&pts]).unwrap().remove(0);
    let best = dets
        .iter()
        .map(|d| perception::boxes::bev_iou(&d.bbox, &car()))
        .fold(0.0, f64::max);
    assert!(best > 0.3, "best IoU {best} among {} detections", dets.len());
}

fn tiny_dataset(dir: &Path, split: Split, samples: usize, images: bool) -> Dataset {
    tiny_dataset_delayed(dir, split, samples, images, 0)
}

fn tiny_dataset_delayed(dir: &Path, split: Split, samples: usize, images: bool, delayed_partners: u64) -> Dataset {
    let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/dair_like.toml");
    let sc = sim::scenario::load(&file, &[]).unwrap();
    let spec = BuildSpec {
        split,
        samples,
        per_world: 2,
        images,
        delayed_partners,
    };
    perception::dataset::build(&sc, "dair_like", &spec, dir, |_, _| {}).unwrap();
    Dataset::open(dir).unwrap()
}

#[test]
fn dataset_round_trips_and_splits_are_disjoint() {
    let tmp = tempfile::tempdir().unwrap();
    let tr = tiny_dataset(&tmp.path().join("train"), Split::Train, 3, false);
    let va = tiny_dataset(&tmp.path().join("val"), Split::Val, 2, false);
    assert_eq!((tr.len(), va.len()), (3, 2));
    assert!(tr.meta.seeds.iter().all(|s| !va.meta.seeds.contains(s)));
    // The seeds behind the shipped model's data (data/dair_like/*/meta.json).
    assert_eq!(
        perception::dataset::split_seed(2024, Split::Train, 0),
        7282002693655502520
    );
    assert_eq!(
        perception::dataset::split_seed(2024, Split::Train, 1),
        12143247768044049587
    );
    assert_eq!(
        perception::dataset::split_seed(2024, Split::Val, 0),
        2931355675447088180
    );
    let s = tr.get(0).unwrap();
    assert_eq!(s.agents.len(), 2);
    assert!(s.agents[s.ego()].points.len() > 1000);
    assert!(s.agents[s.ego()].gt.iter().any(|g| g.own_points > 0));
    assert!(tr.get(3).is_err());
}

#[test]
fn a_dataset_with_delayed_partners_stores_each_samples_agents_some_frames_earlier() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = tiny_dataset_delayed(&tmp.path().join("d"), Split::Train, 4, false, 3);
    let plain = tiny_dataset(&tmp.path().join("p"), Split::Train, 4, false);
    assert!(ds.has_delayed_partners() && !plain.has_delayed_partners());
    assert_eq!(plain.delayed(1).unwrap(), None);
    let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/dair_like.toml");
    let mut sc = sim::scenario::load(&file, &[]).unwrap();
    let mut with = 0;
    for i in 0..ds.len() {
        let s = ds.get(i).unwrap();
        assert_eq!(s, plain.get(i).unwrap(), "the samples themselves are unchanged");
        match ds.delayed(i).unwrap() {
            None => assert_eq!(s.frame, 0, "only frame 0 has no earlier capture"),
            Some(d) => {
                with += 1;
                let expect = perception::delayed::draw_delay(s.seed, s.frame, 3);
                assert_eq!(d.frames_before, expect);
                assert!((1..=3).contains(&d.frames_before));
                assert!((d.staleness_s - d.frames_before as f64 / sc.world.frame_rate_hz).abs() < 1e-12);
                // Exactly that earlier frame of the same world.
                sc.world.seed = s.seed;
                let sim = sim::capture::Simulator::new(&sc);
                let earlier = perception::sample::capture_sample(&sim, s.frame - d.frames_before, false);
                assert_eq!(d.agents, earlier.agents);
                assert_ne!(d.agents, s.agents, "the world moved meanwhile");
            }
        }
    }
    assert!(with >= 2, "{with} samples with delayed partners");
    assert_eq!(ds.delayed_count(), with);
    assert!(ds.delayed(4).is_err());
    let held = (0..ds.len()).find(|&i| ds.delayed(i).unwrap().is_some()).unwrap();
    // A meta.json whose max_frames the entries exceed: the entry is refused, named.
    let dir = tmp.path().join("d");
    let meta_path = dir.join("meta.json");
    let good_meta = std::fs::read(&meta_path).unwrap();
    let mut meta: serde_json::Value = serde_json::from_slice(&good_meta).unwrap();
    meta["delayed"]["max_frames"] = serde_json::json!(0);
    std::fs::write(&meta_path, serde_json::to_vec(&meta).unwrap()).unwrap();
    let err = Dataset::open(&dir).unwrap().delayed(held).unwrap_err().to_string();
    assert!(
        err.contains("delayed.bin") && err.contains("outside 1..=0 frames"),
        "{err}"
    );
    std::fs::write(&meta_path, &good_meta).unwrap();
    // An entry whose lz4 size prefix claims more than its bytes can hold:
    // refused before any buffer of that size exists.
    let (off, _) = meta["delayed"]["index"][held]
        .as_array()
        .map(|e| (e[0].as_u64().unwrap(), e[1].as_u64().unwrap()))
        .unwrap();
    let bin = dir.join("delayed.bin");
    let mut bytes = std::fs::read(&bin).unwrap();
    bytes[off as usize..off as usize + 4].copy_from_slice(&u32::MAX.to_le_bytes());
    std::fs::write(&bin, &bytes).unwrap();
    let err = Dataset::open(&dir).unwrap().delayed(held).unwrap_err().to_string();
    assert!(err.contains("size prefix"), "{err}");
}

#[test]
fn checkpoints_resume_exactly() {
    let tmp = tempfile::tempdir().unwrap();
    let train = tiny_dataset(&tmp.path().join("train"), Split::Train, 4, false);
    let val = tiny_dataset(&tmp.path().join("val"), Split::Val, 1, false);
    let cfg = ModelConfig::tiny();
    let spec = perception::train::TrainSpec {
        steps: 4,
        batch: 1,
        val_every: 0,
        val_samples: 1,
        checkpoint_every: 2,
        ..Default::default()
    };
    let run = |out: &Path, resume: Option<&Path>, steps: u64| {
        let (vars, det) = detector(&cfg);
        let s = perception::train::TrainSpec { steps, ..spec.clone() };
        perception::train::train_lidar(
            perception::train::LidarInput::Ego,
            &det,
            &vars,
            &train,
            &val,
            &s,
            out,
            resume,
            |_| {},
        )
        .unwrap();
        perception::weights::read(out).unwrap()
    };
    let straight = run(&tmp.path().join("a.safetensors"), None, 4);
    // Two steps, then a fresh process-like start from the checkpoint.
    let half = tmp.path().join("b.safetensors");
    run(&half, None, 2);
    let ckpt = perception::train::checkpoint_path(&half);
    let resumed = run(&tmp.path().join("c.safetensors"), Some(&ckpt), 4);
    assert_eq!(straight.tensors.len(), resumed.tensors.len());
    for (name, t) in &straight.tensors {
        let a: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        let b: Vec<f32> = resumed.tensors[name].flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(a, b, "{name} differs after resuming");
    }
}

#[test]
fn camera_encoder_learns_its_column_objective() {
    use perception::camera::{CameraEncoder, ColumnHead, column_loss, column_targets, image_tensor};
    let tmp = tempfile::tempdir().unwrap();
    let ds = tiny_dataset(&tmp.path().join("cam"), Split::Train, 2, true);
    let cfg = ModelConfig::tiny();
    let vars = VarMap::new();
    let vb = VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu);
    let enc = CameraEncoder::new(&cfg.camera, vb.pp("camera")).unwrap();
    let head = ColumnHead::new(cfg.camera.c2, vb.pp("columns")).unwrap();
    let mut images = Vec::new();
    let mut targets = Vec::new();
    for i in 0..ds.len() {
        for cam in &ds.get(i).unwrap().agents[0].cameras {
            images.push(image_tensor(cam, &cfg.camera, &Device::Cpu).unwrap().unwrap());
            targets.extend(column_targets(cam, cfg.camera.w2).unwrap());
        }
    }
    assert!(targets.contains(&1), "some column sees a vehicle");
    let x = Tensor::stack(&images, 0).unwrap();
    let fcam = enc.forward_t(&x, false).unwrap();
    assert_eq!(
        fcam.dims(),
        &[images.len(), cfg.camera.c2, cfg.camera.h2, cfg.camera.w2]
    );
    let mut opt = perception::optim::AdamW::new(perception::train::trainable(&vars), Default::default()).unwrap();
    let mut losses = Vec::new();
    for _ in 0..30 {
        let (loss, _) = column_loss(&head.forward(&enc.forward_t(&x, true).unwrap()).unwrap(), &targets).unwrap();
        losses.push(loss.to_scalar::<f32>().unwrap());
        let g = loss.backward().unwrap();
        opt.step(&g, 3e-3).unwrap();
    }
    assert!(
        losses[29] < 0.6 * losses[0],
        "column loss {} -> {}",
        losses[0],
        losses[29]
    );
}

#[test]
fn weight_files_are_loaded_strictly() {
    let tmp = tempfile::tempdir().unwrap();
    let (vars, det) = detector(&ModelConfig::tiny());
    let path = tmp.path().join("w.safetensors");
    let meta = perception::train::metadata("single_lidar", &det, 0);
    perception::weights::save(&vars, &Default::default(), &meta, &path).unwrap();
    // Loading into the same shape works and reproduces the weights.
    let (vars2, _) = detector(&ModelConfig::tiny());
    let file = perception::weights::read(&path).unwrap();
    perception::weights::load_into(&vars2, &file, &path, &[("arch", "single_lidar"), ("profile", "tiny")]).unwrap();
    // Another profile: the first mismatching tensor is named.
    let (vars3, _) = detector(&ModelConfig::cpu());
    let err = perception::weights::load_into(&vars3, &file, &path, &[])
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("w.safetensors") && err.contains("`backbone.level0.conv0.bn.bias`") && err.contains("shape"),
        "{err}"
    );
    let err = perception::weights::load_into(&vars3, &file, &path, &[("profile", "cpu")])
        .unwrap_err()
        .to_string();
    assert!(err.contains("profile") && err.contains("tiny"), "{err}");
    // A file lacking a tensor names it.
    let partial = VarMap::new();
    let vb = VarBuilder::from_varmap(&partial, DType::F32, &Device::Cpu);
    vb.get_with_hints(3, "head.extra", candle_nn::Init::Const(0.0)).unwrap();
    let err = perception::weights::load_into(&partial, &file, &path, &[])
        .unwrap_err()
        .to_string();
    assert!(err.contains("head.extra") && err.contains("missing"), "{err}");
    // Garbage is a format error naming the file, not a panic.
    let junk = tmp.path().join("junk.safetensors");
    std::fs::write(&junk, b"not weights").unwrap();
    assert!(
        perception::weights::read(&junk)
            .err()
            .unwrap()
            .to_string()
            .contains("junk.safetensors")
    );
}

#[test]
fn empty_clouds_and_frames_without_gt_evaluate_without_nan() {
    let (_, det) = detector(&ModelConfig::tiny());
    let empty: Vec<[f32; 4]> = Vec::new();
    let one = vec![[1.0f32, 1.0, 0.5, 0.1]];
    let out = det.detect(&[&empty, &one]).unwrap();
    assert_eq!(out.len(), 2);
    for d in out.iter().flatten() {
        assert!(d.score.is_finite() && d.bbox.x.is_finite());
    }
    let (loss, _) = det.loss(&[&empty], &[vec![]]).unwrap();
    assert!(loss.to_scalar::<f32>().unwrap().is_finite());
    let frames = vec![perception::eval::FrameDetections {
        seed: 0,
        frame: 0,
        agent: "ego".into(),
        detections: out[0].clone(),
        gt: vec![],
    }];
    let e = perception::eval::score(&frames);
    assert!(e.ap30.is_finite() && e.ap50.is_finite() && e.ap70.is_finite());
}
