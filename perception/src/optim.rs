//! AdamW with inspectable state (so checkpoints resume exactly), a step
//! learning-rate schedule and gradient clipping by global norm, none of which
//! candle-nn provides in a checkpointable form.

use candle_core::{Result, Tensor, Var, backprop::GradStore};
use std::collections::BTreeMap;

/// AdamW hyper-parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamWConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        AdamWConfig {
            lr: 2e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 1e-2,
        }
    }
}

/// AdamW over named variables; moments are kept by name.
pub struct AdamW {
    pub cfg: AdamWConfig,
    vars: Vec<(String, Var)>,
    m: BTreeMap<String, Tensor>,
    v: BTreeMap<String, Tensor>,
    /// Updates applied so far (bias correction uses it).
    pub step: u64,
}

impl AdamW {
    /// `vars` are the trainable variables by name (batch-norm running
    /// statistics must not be among them: they have no gradient).
    pub fn new(vars: Vec<(String, Var)>, cfg: AdamWConfig) -> Result<AdamW> {
        let mut m = BTreeMap::new();
        let mut v = BTreeMap::new();
        for (n, var) in &vars {
            m.insert(n.clone(), var.zeros_like()?);
            v.insert(n.clone(), var.zeros_like()?);
        }
        Ok(AdamW {
            cfg,
            vars,
            m,
            v,
            step: 0,
        })
    }

    /// One update with learning rate `lr`. Variables without a gradient are left alone.
    pub fn step(&mut self, grads: &GradStore, lr: f64) -> Result<()> {
        self.step += 1;
        let c = self.cfg;
        let bc1 = 1.0 - c.beta1.powi(self.step as i32);
        let bc2 = 1.0 - c.beta2.powi(self.step as i32);
        for (name, var) in &self.vars {
            let Some(g) = grads.get(var.as_tensor()) else { continue };
            // Gradients computed by backward still reference the step's forward
            // graph; detaching keeps the moments from chaining every step's
            // graph together (an unbounded memory leak otherwise).
            let g = g.detach();
            let m = self.m.get_mut(name).expect("moment per var");
            let v = self.v.get_mut(name).expect("moment per var");
            *m = ((&*m * c.beta1)? + (&g * (1.0 - c.beta1))?)?.detach();
            *v = ((&*v * c.beta2)? + (g.sqr()? * (1.0 - c.beta2))?)?.detach();
            let update = ((&*m / bc1)? / ((&*v / bc2)?.sqrt()? + c.eps)?)?;
            let decayed = (var.as_tensor() * (1.0 - lr * c.weight_decay))?;
            var.set(&(decayed - (update * lr)?)?)?;
        }
        Ok(())
    }

    /// The moments as named tensors ("adam.m.<var>", "adam.v.<var>") for a checkpoint.
    pub fn state(&self) -> BTreeMap<String, Tensor> {
        let mut out = BTreeMap::new();
        for (n, t) in &self.m {
            out.insert(format!("adam.m.{n}"), t.clone());
        }
        for (n, t) in &self.v {
            out.insert(format!("adam.v.{n}"), t.clone());
        }
        out
    }

    /// Restores moments and the step count saved by [`AdamW::state`].
    pub fn restore(&mut self, tensors: &std::collections::HashMap<String, Tensor>, step: u64) -> Result<()> {
        for (n, _) in &self.vars {
            for (prefix, store) in [("adam.m.", &mut self.m), ("adam.v.", &mut self.v)] {
                let key = format!("{prefix}{n}");
                let t = tensors
                    .get(&key)
                    .ok_or_else(|| candle_core::Error::Msg(format!("checkpoint lacks optimizer tensor `{key}`")))?;
                store.insert(n.clone(), t.clone());
            }
        }
        self.step = step;
        Ok(())
    }

    /// Global L2 norm of the gradients of the optimised variables.
    pub fn grad_norm(&self, grads: &GradStore) -> Result<f64> {
        let mut sum = 0.0f64;
        for (_, var) in &self.vars {
            if let Some(g) = grads.get(var.as_tensor()) {
                sum += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
            }
        }
        Ok(sum.sqrt())
    }
}

/// Scales every gradient so their global norm is at most `max_norm`;
/// returns the norm before clipping. Non-finite norms are reported, not applied.
pub fn clip_grad_norm(opt: &AdamW, grads: &mut GradStore, max_norm: f64) -> Result<f64> {
    let norm = opt.grad_norm(grads)?;
    if norm.is_finite() && norm > max_norm {
        let scale = max_norm / (norm + 1e-6);
        for (_, var) in &opt.vars {
            if let Some(g) = grads.get(var.as_tensor()) {
                let scaled = (g * scale)?;
                grads.insert(var.as_tensor(), scaled);
            }
        }
    }
    Ok(norm)
}

/// Step schedule with linear warm-up: `base` for most of training, times
/// `gamma` after each milestone (fractions of the total steps).
#[derive(Debug, Clone, PartialEq)]
pub struct StepSchedule {
    pub base: f64,
    pub warmup: u64,
    pub milestones: Vec<f64>,
    pub gamma: f64,
    pub total: u64,
}

impl StepSchedule {
    /// Learning rate at step `s` (0-based).
    pub fn lr(&self, s: u64) -> f64 {
        if s < self.warmup {
            return self.base * (s + 1) as f64 / self.warmup as f64;
        }
        let passed = self
            .milestones
            .iter()
            .filter(|&&f| s as f64 >= f * self.total as f64)
            .count();
        self.base * self.gamma.powi(passed as i32)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn adamw_minimises_a_quadratic_and_clipping_bounds_the_norm() {
        let dev = Device::Cpu;
        let x = Var::new(&[3f32, -2.0], &dev).unwrap();
        let mut opt = AdamW::new(
            vec![("x".into(), x.clone())],
            AdamWConfig {
                lr: 0.1,
                weight_decay: 0.0,
                ..Default::default()
            },
        )
        .unwrap();
        for _ in 0..300 {
            let loss = x.as_tensor().sqr().unwrap().sum_all().unwrap();
            let mut g = loss.backward().unwrap();
            let n = clip_grad_norm(&opt, &mut g, 1.0).unwrap();
            assert!(n.is_finite());
            assert!(opt.grad_norm(&g).unwrap() <= 1.0 + 1e-4);
            opt.step(&g, 0.1).unwrap();
        }
        let v = x.as_tensor().to_vec1::<f32>().unwrap();
        assert!(v.iter().all(|a| a.abs() < 0.05), "{v:?}");
        let s = StepSchedule {
            base: 1.0,
            warmup: 10,
            milestones: vec![0.5, 0.8],
            gamma: 0.1,
            total: 100,
        };
        assert!((s.lr(0) - 0.1).abs() < 1e-12);
        assert_eq!(s.lr(10), 1.0);
        assert!((s.lr(50) - 0.1).abs() < 1e-12);
        assert!((s.lr(85) - 0.01).abs() < 1e-12);
    }
}
