//! HEAL-style pyramid fusion: every agent's multi-scale BEV features (the
//! backbone levels) are scored per cell by an occupancy head, features and
//! scores are warped into the ego frame, and at every level the agents are
//! combined with a softmax over their scores (cells an agent does not cover
//! have score zero and are excluded). The fused levels are upsampled to the
//! first level's resolution, concatenated and shrunk by a 3x3 conv.
//!
//! Delay-aware fusion (models trained with delayed partners): an agent's
//! softmax logit also loses a learned rate per level times the staleness of
//! its data, so a stale partner weighs less where the ego sees the cell too
//! (a moving object it saw earlier is elsewhere now) and keeps the cells
//! only it covers (V2X-ViT's delay awareness, in the form of one rate per
//! level).

use crate::config::LevelSpec;
use crate::layers::{ConvBnRelu, LevelUp};
use crate::sampler::BilinearSampler;
use crate::warp::warp;
use candle_core::{Result, Tensor};
use candle_nn::{Linear, VarBuilder};

/// Occupancy supervision weights per level (the reference's).
pub const OCCUPANCY_WEIGHTS: [f64; 3] = [0.4, 0.2, 0.1];

/// The softmax temperature of HEAL's fusion.
pub const DEFAULT_TEMPERATURE: f64 = 1.0;

/// The fusion module (its per-agent encoder is the detector's backbone).
#[derive(Debug, Clone)]
pub struct PyramidFusion {
    /// Agents are weighted by softmax(temperature x score). HEAL's 1.0
    /// gives an agent that alone sees a cell at most e / (e + n - 1) of
    /// the weight; a larger value lets it take nearly all of it.
    pub temperature: f64,
    occ: Vec<Linear>,
    ups: Vec<LevelUp>,
    shrink: ConvBnRelu,
    /// Per level, the variable whose softplus is the logit an agent loses
    /// per second of staleness; None: staleness is ignored (models trained
    /// before delay awareness).
    stale_rates: Option<Vec<Tensor>>,
}

/// The variable names of the delay rates, under the fusion's prefix.
pub const STALE_RATE_PREFIX: &str = "stale_rate";

/// Per-agent occupancy logits per level, in each agent's own frame, for supervision.
pub type OccupancyLogits = Vec<Vec<Tensor>>;

impl PyramidFusion {
    pub fn new(levels: &[LevelSpec], up_channels: usize, out_channels: usize, vb: VarBuilder) -> Result<PyramidFusion> {
        // Occupancy bias starts at a 1% foreground prior, as focal training expects.
        let prior = -((1.0f64 - 0.01) / 0.01).ln();
        let occ = levels
            .iter()
            .enumerate()
            .map(|(i, l)| {
                let v = vb.pp(format!("occ{i}"));
                let w = v.get_with_hints((1, l.channels), "weight", candle_nn::init::DEFAULT_KAIMING_NORMAL)?;
                let b = v.get_with_hints(1, "bias", candle_nn::Init::Const(prior))?;
                Ok(Linear::new(w, Some(b)))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(PyramidFusion {
            temperature: DEFAULT_TEMPERATURE,
            occ,
            ups: LevelUp::for_levels(levels, up_channels, &vb)?,
            shrink: ConvBnRelu::new(up_channels * levels.len(), out_channels, 3, 1, vb.pp("shrink"))?,
            stale_rates: None,
        })
    }

    /// Makes the fusion delay-aware: one rate variable per level
    /// (`stale_rate{l}`, starting at 0, i.e. a rate of ln 2 per second).
    pub fn with_delay_awareness(mut self, vb: VarBuilder) -> Result<PyramidFusion> {
        let rates = (0..self.occ.len())
            .map(|l| vb.get_with_hints(1, &format!("{STALE_RATE_PREFIX}{l}"), candle_nn::Init::Const(0.0)))
            .collect::<Result<Vec<_>>>()?;
        self.stale_rates = Some(rates);
        Ok(self)
    }

    /// Whether staleness lowers an agent's weight.
    pub fn delay_aware(&self) -> bool {
        self.stale_rates.is_some()
    }

    /// The logit per second of staleness level `l` takes off (None: not delay-aware).
    pub fn stale_rate(&self, l: usize) -> Result<Option<f64>> {
        match &self.stale_rates {
            None => Ok(None),
            Some(r) => Ok(Some(softplus(&r[l])?.to_vec1::<f32>()?[0] as f64)),
        }
    }

    /// Occupancy logits [1, 1, H, W] of one level's features [1, C, H, W].
    pub fn occupancy(&self, level: usize, f: &Tensor) -> Result<Tensor> {
        let (b, _, h, w) = f.dims4()?;
        let occ = &self.occ[level];
        // [B, H*W, 1] is already the cells in (row, column) order.
        let logits = crate::layers::per_cell_product(f, occ.weight())?;
        let logits = match occ.bias() {
            Some(bias) => logits.broadcast_add(bias)?,
            None => logits,
        };
        logits.reshape((b, 1, h, w))
    }

    /// Fuses agents. `per_agent[a][l]` is agent a's level-l map [1, C_l, H_l, W_l]
    /// in its own frame; `warps[a][l]` brings it into the ego frame (None:
    /// already there, e.g. the ego); `staleness_s[a]` is how old agent a's
    /// data is (seconds; used when delay-aware). Returns the fused map
    /// [1, out, H_0, W_0] and every agent's occupancy logits.
    pub fn forward(
        &self,
        per_agent: &[Vec<Tensor>],
        warps: &[Vec<Option<BilinearSampler>>],
        staleness_s: &[f64],
        train: bool,
    ) -> Result<(Tensor, OccupancyLogits)> {
        // [A, 1, 1, 1] seconds, when any agent's data is stale and the fusion heeds it.
        let staleness = match &self.stale_rates {
            Some(_) if staleness_s.iter().any(|&s| s > 0.0) => {
                let v: Vec<f32> = staleness_s.iter().map(|&s| s as f32).collect();
                Some(Tensor::from_vec(
                    v,
                    (staleness_s.len(), 1, 1, 1),
                    per_agent[0][0].device(),
                )?)
            }
            _ => None,
        };
        let mut logits: OccupancyLogits = vec![Vec::new(); per_agent.len()];
        let mut fused_levels = Vec::with_capacity(self.occ.len());
        for l in 0..self.occ.len() {
            let mut feats = Vec::with_capacity(per_agent.len());
            let mut scores = Vec::with_capacity(per_agent.len());
            for (a, levels) in per_agent.iter().enumerate() {
                let f = &levels[l];
                let z = self.occupancy(l, f)?;
                let s = (candle_nn::ops::sigmoid(&z)? + 1e-4)?;
                logits[a].push(z);
                match &warps[a][l] {
                    Some(w) => {
                        feats.push(warp(f, w)?);
                        scores.push(warp(&s, w)?);
                    }
                    None => {
                        feats.push(f.clone());
                        scores.push(s);
                    }
                }
            }
            let penalty = match (&staleness, &self.stale_rates) {
                (Some(st), Some(rates)) => Some(st.broadcast_mul(&softplus(&rates[l])?)?),
                _ => None,
            };
            let wts = agent_weights(&Tensor::cat(&scores, 0)?, self.temperature, penalty.as_ref())?;
            fused_levels.push(weighted_sum(&feats, &wts)?);
        }
        let ups = fused_levels
            .iter()
            .zip(&self.ups)
            .map(|(f, u)| u.forward_t(f, train))
            .collect::<Result<Vec<_>>>()?;
        Ok((self.shrink.forward_t(&Tensor::cat(&ups, 1)?, train)?, logits))
    }
}

/// Every agent's weight per cell, [A, 1, H, W] from scores [A, 1, H, W]:
/// softmax over agents of `temperature` x score minus the agent's
/// `penalty` ([A, 1, 1, 1], delay-aware fusion), cells where an agent's
/// score is 0 (outside its warped map) excluded from its softmax.
pub fn agent_weights(scores: &Tensor, temperature: f64, penalty: Option<&Tensor>) -> Result<Tensor> {
    let covered = scores.gt(0.0)?.to_dtype(scores.dtype())?;
    let logits = (scores * temperature)?;
    let logits = match penalty {
        Some(p) => logits.broadcast_sub(p)?,
        None => logits,
    };
    let e = (logits.exp()? * covered)?;
    let denom = (e.sum_keepdim(0)? + 1e-12)?;
    e.broadcast_div(&denom)
}

/// The agents' maps `feats` ([1, C, H, W] each) weighted per cell by
/// `wts` ([A, 1, H, W]) and summed, accumulated agent by agent in order:
/// the same sums as stacking the maps, multiplying and reducing over the
/// agents, without the stacked copy and candle's strided reduction over
/// the first dimension (5% of a ptp fusion between them).
pub fn weighted_sum(feats: &[Tensor], wts: &Tensor) -> Result<Tensor> {
    let mut sum: Option<Tensor> = None;
    for (a, f) in feats.iter().enumerate() {
        let term = f.broadcast_mul(&wts.narrow(0, a, 1)?)?;
        sum = Some(match sum {
            None => term,
            Some(s) => (s + term)?,
        });
    }
    sum.ok_or_else(|| candle_core::Error::Msg("pyramid fusion of no agents".into()))
}

/// ln(1 + e^x), elementwise: a rate that stays positive.
fn softplus(x: &Tensor) -> Result<Tensor> {
    (x.exp()? + 1.0)?.log()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::warp::{BevGeometry, warp_sampler};
    use candle_core::{DType, Device, Module, Var};
    use candle_nn::VarMap;
    use sim::frames::ground_pose;

    fn levels() -> Vec<LevelSpec> {
        vec![
            LevelSpec {
                channels: 4,
                blocks: 1,
                stride: 1,
            },
            LevelSpec {
                channels: 8,
                blocks: 1,
                stride: 2,
            },
        ]
    }

    fn geoms() -> Vec<BevGeometry> {
        (0..2)
            .map(|l| BevGeometry {
                x_min: -6.4,
                y_min: -3.2,
                cell_m: 0.8 * (1 << l) as f64,
                width: 16 >> l,
                height: 8 >> l,
            })
            .collect()
    }

    fn maps(dev: &Device, seed: f32) -> Vec<Tensor> {
        geoms()
            .iter()
            .zip(levels())
            .map(|(g, l)| {
                let n = l.channels * g.height * g.width;
                let v: Vec<f32> = (0..n).map(|i| (i as f32 * 0.37 + seed).sin()).collect();
                Tensor::from_vec(v, (1, l.channels, g.height, g.width), dev).unwrap()
            })
            .collect()
    }

    #[test]
    fn weighted_sum_equals_stacking_weighting_and_reducing_over_agents() {
        let dev = Device::Cpu;
        for agents in [1, 2, 4] {
            let feats: Vec<Var> = (0..agents)
                .map(|_| Var::randn(0f32, 1.0, (1, 5, 3, 7), &dev).unwrap())
                .collect();
            let wts = Var::rand(0f32, 1.0, (agents, 1, 3, 7), &dev).unwrap();
            let maps: Vec<Tensor> = feats.iter().map(|v| v.as_tensor().clone()).collect();
            let fast = weighted_sum(&maps, &wts).unwrap();
            let reference = Tensor::cat(&maps, 0)
                .unwrap()
                .broadcast_mul(&wts)
                .unwrap()
                .sum_keepdim(0)
                .unwrap();
            assert_eq!(fast.dims(), &[1, 5, 3, 7]);
            assert!(
                crate::test_support::max_abs_diff(&fast, &reference) < 1e-6,
                "{agents} agents"
            );
            let g = Tensor::randn(0f32, 1.0, (1, 5, 3, 7), &dev).unwrap();
            let gf = (fast * &g).unwrap().sum_all().unwrap().backward().unwrap();
            let gr = (reference * &g).unwrap().sum_all().unwrap().backward().unwrap();
            for v in feats.iter().map(Var::as_tensor).chain([wts.as_tensor()]) {
                let d = crate::test_support::max_abs_diff(gf.get(v).unwrap(), gr.get(v).unwrap());
                assert!(d < 1e-5, "{agents} agents: {d}");
            }
        }
        assert!(weighted_sum(&[], &Tensor::zeros((0, 1, 3, 7), DType::F32, &dev).unwrap()).is_err());
    }

    #[test]
    fn occupancy_logits_are_the_linear_map_of_every_cell_in_place() {
        let dev = Device::Cpu;
        let vars = VarMap::new();
        let fusion = PyramidFusion::new(&levels(), 4, 6, VarBuilder::from_varmap(&vars, DType::F32, &dev)).unwrap();
        for (l, f) in maps(&dev, 0.3).iter().enumerate() {
            let (_, c, h, w) = f.dims4().unwrap();
            let logits = fusion.occupancy(l, f).unwrap();
            assert_eq!(logits.dims(), &[1, 1, h, w]);
            // Cell (y, x) is the linear layer of that cell's channels.
            let cells = f.permute((0, 2, 3, 1)).unwrap().reshape((h * w, c)).unwrap();
            let reference = fusion.occ[l].forward(&cells).unwrap().reshape((1, 1, h, w)).unwrap();
            assert!(
                crate::test_support::max_abs_diff(&logits, &reference) < 1e-5,
                "level {l}"
            );
        }
    }

    #[test]
    fn co_located_copies_and_agents_off_the_map_change_nothing() {
        let dev = Device::Cpu;
        let vars = VarMap::new();
        let fusion = PyramidFusion::new(&levels(), 4, 6, VarBuilder::from_varmap(&vars, DType::F32, &dev)).unwrap();
        let ego = maps(&dev, 0.0);
        let (alone, _) = fusion
            .forward(std::slice::from_ref(&ego), &[vec![None, None]], &[0.0], false)
            .unwrap();
        // The same agent twice at the same pose: softmax gives 1/2 each -> same result.
        let (twice, _) = fusion
            .forward(
                &[ego.clone(), ego.clone()],
                &[vec![None, None], vec![None, None]],
                &[0.0, 0.0],
                false,
            )
            .unwrap();
        let d = crate::test_support::max_abs_diff(&alone, &twice);
        assert!(d < 1e-5, "{d}");
        // Another agent 500 m away covers no ego cell: it is excluded everywhere.
        let far = ground_pose(500.0, 0.0, 0.0);
        let w: Vec<Option<BilinearSampler>> = geoms()
            .iter()
            .map(|g| Some(warp_sampler(g, &far.inverse(), &dev).unwrap()))
            .collect();
        let (with_far, logits) = fusion
            .forward(
                &[ego.clone(), maps(&dev, 1.0)],
                &[vec![None, None], w],
                &[0.0, 0.0],
                false,
            )
            .unwrap();
        let d = crate::test_support::max_abs_diff(&alone, &with_far);
        assert!(d < 1e-5, "{d}");
        assert_eq!(logits.len(), 2);
        assert_eq!(logits[1][1].dims(), &[1, 1, 4, 8]);
        assert_eq!(alone.dims(), &[1, 6, 8, 16]);
    }

    #[test]
    fn a_second_agent_changes_covered_cells_and_gradients_reach_both() {
        let dev = Device::Cpu;
        let vars = VarMap::new();
        let fusion = PyramidFusion::new(&levels(), 4, 6, VarBuilder::from_varmap(&vars, DType::F32, &dev)).unwrap();
        let ego: Vec<Var> = maps(&dev, 0.0).iter().map(|t| Var::from_tensor(t).unwrap()).collect();
        let other: Vec<Var> = maps(&dev, 2.0).iter().map(|t| Var::from_tensor(t).unwrap()).collect();
        let shift = ground_pose(1.6, 0.0, 0.0);
        let w: Vec<Option<BilinearSampler>> = geoms()
            .iter()
            .map(|g| Some(warp_sampler(g, &shift.inverse(), &dev).unwrap()))
            .collect();
        let agents = vec![
            ego.iter().map(|v| v.as_tensor().clone()).collect::<Vec<_>>(),
            other.iter().map(|v| v.as_tensor().clone()).collect(),
        ];
        let (out, logits) = fusion
            .forward(&agents, &[vec![None, None], w], &[0.0, 0.0], true)
            .unwrap();
        let loss = (out.sqr().unwrap().sum_all().unwrap() + logits[1][0].sum_all().unwrap()).unwrap();
        let g = loss.backward().unwrap();
        for v in ego.iter().chain(&other) {
            let n = crate::test_support::max_abs(g.get(v.as_tensor()).unwrap());
            assert!(n > 0.0);
        }
        for (name, v) in vars.data().lock().unwrap().iter().filter(|(n, _)| n.starts_with("occ")) {
            assert!(g.get(v.as_tensor()).is_some(), "no gradient for {name}");
        }
    }

    #[test]
    fn temperature_lets_the_one_agent_that_sees_a_cell_take_its_weight() {
        let dev = Device::Cpu;
        // Two agents, two cells: cell 0 seen by agent 0 only (score 1 vs
        // the floor 1e-4), cell 1 outside agent 1's map (score 0).
        let s = Tensor::from_vec(vec![1.0001f32, 1.0001, 1e-4, 0.0], (2, 1, 1, 2), &dev).unwrap();
        let w = |t: f64| -> Vec<f32> {
            agent_weights(&s, t, None)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap()
        };
        let heal = w(DEFAULT_TEMPERATURE);
        let e = std::f32::consts::E;
        assert!((heal[0] - e / (e + 1.0)).abs() < 1e-4, "{heal:?}");
        assert!((heal[1] - 1.0).abs() < 1e-6 && heal[3] == 0.0, "{heal:?}");
        let sharp = w(10.0);
        assert!(sharp[0] > 0.9999 && sharp[2] < 1e-4, "{sharp:?}");
        // Weights sum to one per cell at any temperature.
        for v in [heal, sharp] {
            assert!((v[0] + v[2] - 1.0).abs() < 1e-6 && (v[1] + v[3] - 1.0).abs() < 1e-6);
        }
    }

    #[test]
    fn a_stale_agent_weighs_less_where_others_see_and_keeps_what_only_it_sees() {
        let dev = Device::Cpu;
        // Cell 0 seen by both agents alike, cell 1 by agent 1 only.
        let s = Tensor::from_vec(vec![0.5f32, 0.0, 0.5, 0.5], (2, 1, 1, 2), &dev).unwrap();
        let penalty = Tensor::from_vec(vec![0.0f32, 0.7], (2, 1, 1, 1), &dev).unwrap();
        let w: Vec<f32> = agent_weights(&s, 1.0, Some(&penalty))
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let stale = (-0.7f32).exp();
        assert!((w[2] - stale / (1.0 + stale)).abs() < 1e-6, "{w:?}");
        assert!((w[0] + w[2] - 1.0).abs() < 1e-6);
        assert!((w[3] - 1.0).abs() < 1e-6 && w[1] == 0.0, "{w:?}");
    }

    #[test]
    fn delay_awareness_changes_nothing_when_every_agent_is_fresh_and_learns_from_stale_ones() {
        let dev = Device::Cpu;
        let vars = VarMap::new();
        let vb = VarBuilder::from_varmap(&vars, DType::F32, &dev);
        let plain = PyramidFusion::new(&levels(), 4, 6, vb.clone()).unwrap();
        let aware = plain.clone().with_delay_awareness(vb).unwrap();
        assert!(aware.delay_aware() && !plain.delay_aware());
        assert!((aware.stale_rate(0).unwrap().unwrap() - std::f64::consts::LN_2).abs() < 1e-6);
        let shift = ground_pose(1.6, 0.0, 0.0);
        let w = || -> Vec<Option<BilinearSampler>> {
            geoms()
                .iter()
                .map(|g| Some(warp_sampler(g, &shift.inverse(), &dev).unwrap()))
                .collect()
        };
        let agents = vec![maps(&dev, 0.0), maps(&dev, 2.0)];
        let run = |f: &PyramidFusion, st: &[f64]| f.forward(&agents, &[vec![None, None], w()], st, false).unwrap().0;
        let fresh = run(&plain, &[0.0, 0.0]);
        assert_eq!(
            crate::test_support::max_abs_diff(&fresh, &run(&aware, &[0.0, 0.0])),
            0.0,
            "fresh data: the same map"
        );
        assert_eq!(
            crate::test_support::max_abs_diff(&fresh, &run(&plain, &[0.0, 0.3])),
            0.0,
            "a model that is not delay-aware ignores staleness"
        );
        assert!(crate::test_support::max_abs_diff(&fresh, &run(&aware, &[0.0, 0.3])) > 1e-4);
        // The rates learn from stale samples.
        let (out, _) = aware
            .forward(&agents, &[vec![None, None], w()], &[0.0, 0.3], true)
            .unwrap();
        let g = out.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let data = vars.data().lock().unwrap();
        let rate = data.get("stale_rate0").unwrap();
        let grad = g
            .get(rate.as_tensor())
            .unwrap()
            .abs()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(grad > 0.0, "rate gradient {grad}");
    }
}
