//! Where a training step's time goes (quick manual profile).
use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use perception::config::ModelConfig;
use perception::dataset::Dataset;
use perception::detector::LidarDetector;
use std::time::Instant;

fn main() {
    let dir = std::env::args().nth(1).expect("dataset dir");
    let ds = Dataset::open(std::path::Path::new(&dir)).unwrap();
    let cfg = ModelConfig::cpu();
    let vars = VarMap::new();
    let det = LidarDetector::new(&cfg, VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu)).unwrap();
    let t = Instant::now();
    let samples: Vec<_> = (0..4).map(|i| ds.get(i).unwrap()).collect();
    println!("load 4: {:?}", t.elapsed());
    let clouds: Vec<Vec<[f32; 4]>> = samples.iter().map(|s| s.agents[s.ego()].points.clone()).collect();
    let refs: Vec<&[[f32; 4]]> = clouds.iter().map(|c| c.as_slice()).collect();
    let gts: Vec<_> = samples
        .iter()
        .map(|s| perception::eval::train_gt(&s.agents[s.ego()], &cfg.grid))
        .collect();
    let t = Instant::now();
    let _ = perception::pillars::pillarise(&cfg.grid, 32, &refs);
    println!("pillarise 4: {:?}", t.elapsed());
    let t = Instant::now();
    let _: Vec<_> = gts.iter().map(|g| det.targets(g)).collect();
    println!("targets 4: {:?}", t.elapsed());
    for _ in 0..2 {
        let t = Instant::now();
        let bev = det.bev(&refs, true).unwrap();
        println!("bev fwd: {:?} {:?}", t.elapsed(), bev.dims());
        let t = Instant::now();
        let (loss, _) = det.loss(&refs, &gts).unwrap();
        println!("loss fwd: {:?}", t.elapsed());
        let t = Instant::now();
        let _g = loss.backward().unwrap();
        println!("backward: {:?}", t.elapsed());
    }
}
