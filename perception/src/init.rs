//! Seeded weight initialisation. candle draws initial weights from an
//! unseeded thread RNG, so two builds of the same model differ; training is
//! only reproducible once every variable is re-drawn from a seeded stream.

use candle_core::{Result, Tensor};
use candle_nn::VarMap;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

/// Re-initialises every variable in name order from `seed`: weight matrices
/// and kernels Kaiming-normal (fan-in = elements / output rows, ReLU gain),
/// output-layer weights (detection head, occupancy heads, RG-Attn output
/// projections, so the residual starts near zero) N(0, 0.01), learnable
/// positional tensors N(0, 0.02), biases zero, batch-norm scales one,
/// running statistics (0, 1). The class and occupancy biases keep their
/// focal-loss prior.
pub fn seeded_init(vars: &VarMap, seed: u64) -> Result<()> {
    let data = vars.data().lock().expect("var map lock");
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for name in names {
        let var = &data[name];
        let dims = var.dims().to_vec();
        let n: usize = dims.iter().product();
        let is_bn = name.contains(".bn.");
        let value: Option<Vec<f32>> = if name.ends_with("running_mean") {
            Some(vec![0.0; n])
        } else if name.ends_with("running_var") || (name.ends_with("weight") && is_bn) {
            Some(vec![1.0; n])
        } else if name.ends_with("pe_bev") || name.ends_with("pe_cam") {
            let normal = Normal::new(0.0, 0.02).expect("positive std");
            Some((0..n).map(|_| normal.sample(&mut rng) as f32).collect())
        } else if name.ends_with("weight") && (name.starts_with("head.") || is_output_layer(name)) {
            // Output layers start small so the first losses are the prior's, not noise.
            let normal = Normal::new(0.0, 0.01).expect("positive std");
            Some((0..n).map(|_| normal.sample(&mut rng) as f32).collect())
        } else if name.ends_with("weight") && dims.len() >= 2 {
            let fan_in = (n / dims[0]).max(1) as f64;
            let normal = Normal::new(0.0, (2.0 / fan_in).sqrt()).expect("positive std");
            Some((0..n).map(|_| normal.sample(&mut rng) as f32).collect())
        } else if name.ends_with("bias") && name != "head.cls.bias" && !is_occupancy(name) {
            Some(vec![0.0; n])
        } else {
            None
        };
        if let Some(v) = value {
            var.set(&Tensor::from_vec(v, dims, var.device())?)?;
        }
    }
    Ok(())
}

fn is_occupancy(name: &str) -> bool {
    name.starts_with("fusion.occ")
}

/// Layers whose output is a logit or a residual term.
fn is_output_layer(name: &str) -> bool {
    is_occupancy(name) || (name.starts_with("rg") && name.contains(".out."))
}
