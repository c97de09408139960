//! The `[channel]` table: how each sender's link to the ego behaves. Plain
//! data; the behaviour lives in the `channel_emulator` crate.
//!
//! ```toml
//! [channel]
//! shared_medium_mbps = 27.0          # optional: all links contend for this capacity
//! [channel.default]                  # every link unless overridden
//! rate_mbps = 27.0
//! latency_ms = 10.0
//! jitter = { kind = "normal", ms = 2.0 }
//! loss = { kind = "gilbert_elliott", p_gb = 0.01, p_bg = 0.3, loss_good = 0.0, loss_bad = 0.5 }
//! pose_noise = { sigma_p_m = 0.2, sigma_r_deg = 0.2 }
//! codec = ["int8", "lz4"]
//! [channel.links.rsu]                # per-sender overrides, by agent name
//! rate_mbps = 6.0
//! ```

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
pub use wire::CodecId;

/// Delay variation added to a link's fixed latency.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Jitter {
    #[default]
    None,
    /// Uniform in [-ms, +ms].
    Uniform { ms: f64 },
    /// Normal with standard deviation `ms`.
    Normal { ms: f64 },
    /// Heavy-tailed extra delay >= 0 with mean `ms` (Pareto, tail index `shape` > 1).
    Pareto { ms: f64, shape: f64 },
}

/// Fragment loss model.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum LossModel {
    #[default]
    None,
    /// Each fragment lost independently with probability `p`.
    Bernoulli { p: f64 },
    /// Good/bad Markov chain stepping per fragment: p_gb = P(good -> bad),
    /// p_bg = P(bad -> good); fragments are lost with `loss_good` / `loss_bad`.
    GilbertElliott {
        p_gb: f64,
        p_bg: f64,
        loss_good: f64,
        loss_bad: f64,
    },
}

/// Which message a full queue gives up.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum DropPolicy {
    /// The arriving message is dropped.
    #[default]
    DropNewest,
    /// Waiting messages are dropped, oldest first, until the new one fits.
    DropOldest,
}

/// Pose-noise distribution.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum NoiseDistribution {
    #[default]
    Gaussian,
    /// Laplace with the same standard deviation.
    Laplace,
}

/// Noise on the transmitted sender pose (never on ground truth).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct PoseNoise {
    /// Standard deviation on x and y, metres.
    #[serde(default)]
    pub sigma_p_m: f64,
    /// Standard deviation on yaw, degrees.
    #[serde(default)]
    pub sigma_r_deg: f64,
    #[serde(default)]
    pub distribution: NoiseDistribution,
}

/// Settings of one link. In `[channel.default]` every field has a default;
/// in `[channel.links.<agent>]` only the fields given override the default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct LinkSpec {
    /// Link rate, megabits per second (default 27, the 802.11p maximum).
    pub rate_mbps: Option<f64>,
    /// Fixed one-way latency, milliseconds (default 10).
    pub latency_ms: Option<f64>,
    pub jitter: Option<Jitter>,
    pub loss: Option<LossModel>,
    /// Maximum transmission unit, bytes (default 1500).
    pub mtu_bytes: Option<u32>,
    /// Header bytes per fragment (default 52: MAC + IP + UDP + fragment header).
    pub fragment_overhead_bytes: Option<u32>,
    /// Sender queue capacity, bytes (default 16 MB).
    pub queue_bytes: Option<u64>,
    pub drop_policy: Option<DropPolicy>,
    /// Bytes a sender may put on the air per frame; more is dropped (default: no budget).
    pub frame_budget_bytes: Option<u64>,
    /// A message not yet sent whole this long after its capture is
    /// discarded at the sender, whether still queued or mid-transmission
    /// (the link is free for the next one at once), like the discard timer
    /// of a cellular radio's PDCP layer; milliseconds (default: never).
    pub discard_after_ms: Option<f64>,
    /// A message arriving later than capture + deadline is late (default 100 ms).
    pub deadline_ms: Option<f64>,
    /// Deliver tensors with lost fragments, with a mask, instead of losing the message (default false).
    pub partial_delivery: Option<bool>,
    /// Allow jitter to reorder messages on the link (default false).
    pub reorder: Option<bool>,
    pub pose_noise: Option<PoseNoise>,
    /// Codec chain applied to tensors, lossy stage first (default none).
    pub codec: Option<Vec<CodecId>>,
    /// zlib level 0..=9 (default 6).
    pub zlib_level: Option<u32>,
    /// How the link changes during the run (`[[channel.links.<agent>.schedule]]`,
    /// or `[[channel.default.schedule]]` for every link), in frame order.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub schedule: Option<Vec<LinkStep>>,
}

/// From frame `from_frame` on (its capture time), the link's physical
/// fields given here replace the ones in effect; the fields not given keep
/// their values. The link's framing, deadline, codec and noise stay as
/// they are for the whole run (the receiver's frame assembly reads the
/// deadline).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct LinkStep {
    pub from_frame: u64,
    pub rate_mbps: Option<f64>,
    pub latency_ms: Option<f64>,
    pub jitter: Option<Jitter>,
    pub loss: Option<LossModel>,
}

/// A link step with every field resolved: what is in effect from `from_frame` on.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ResolvedStep {
    pub from_frame: u64,
    pub rate_mbps: f64,
    pub latency_ms: f64,
    pub jitter: Jitter,
    pub loss: LossModel,
}

/// From frame `from_frame` on, the shared medium's capacity (`[[channel.schedule]]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MediumStep {
    pub from_frame: u64,
    pub shared_medium_mbps: f64,
}

/// The whole `[channel]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct ChannelConfig {
    /// Capacity of a medium all links share, megabits per second (default: none).
    #[serde(default)]
    pub shared_medium_mbps: Option<f64>,
    /// Settings of every link.
    #[serde(default)]
    pub default: LinkSpec,
    /// Per-sender overrides, keyed by agent name.
    #[serde(default)]
    pub links: BTreeMap<String, LinkSpec>,
    /// How the shared medium's capacity changes during the run, in frame order.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub schedule: Vec<MediumStep>,
}

/// A link's settings with every default applied: the one link configuration
/// the link model (channel emulator) and the frame assembler (fusion server)
/// both read, with the unit conversions they share.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ResolvedLink {
    pub rate_mbps: f64,
    pub latency_ms: f64,
    pub jitter: Jitter,
    pub loss: LossModel,
    pub mtu_bytes: u32,
    pub fragment_overhead_bytes: u32,
    pub queue_bytes: u64,
    pub drop_policy: DropPolicy,
    pub frame_budget_bytes: Option<u64>,
    pub discard_after_ms: Option<f64>,
    pub deadline_ms: f64,
    pub partial_delivery: bool,
    pub reorder: bool,
    pub pose_noise: PoseNoise,
    pub codec: Vec<CodecId>,
    pub zlib_level: u32,
    /// The link's changes during the run, in frame order.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub schedule: Vec<ResolvedStep>,
}

impl ResolvedLink {
    /// `self` with `steps` resolved: each step's fields over the ones in
    /// effect before it.
    fn with_schedule(mut self, steps: &[LinkStep]) -> ResolvedLink {
        let (mut rate, mut latency, mut jitter, mut loss) = (self.rate_mbps, self.latency_ms, self.jitter, self.loss);
        self.schedule = steps
            .iter()
            .map(|s| {
                rate = s.rate_mbps.unwrap_or(rate);
                latency = s.latency_ms.unwrap_or(latency);
                jitter = s.jitter.unwrap_or(jitter);
                loss = s.loss.unwrap_or(loss);
                ResolvedStep {
                    from_frame: s.from_frame,
                    rate_mbps: rate,
                    latency_ms: latency,
                    jitter,
                    loss,
                }
            })
            .collect();
        self
    }

    /// Link rate, bits per second.
    pub fn rate_bps(&self) -> f64 {
        self.rate_mbps * 1e6
    }

    /// Fixed one-way latency, microseconds.
    pub fn latency_us(&self) -> f64 {
        self.latency_ms * 1e3
    }

    /// The deadline, microseconds after capture, rounded to the nearest
    /// microsecond: the one conversion the link model (late or not) and the
    /// frame assembler (when to stop waiting) share.
    pub fn deadline_us(&self) -> u64 {
        (self.deadline_ms * 1e3).round() as u64
    }

    /// How long after capture an unsent message is discarded, microseconds.
    pub fn discard_after_us(&self) -> Option<f64> {
        self.discard_after_ms.map(|ms| ms * 1e3)
    }

    /// Fragments a message of `payload` bytes needs.
    pub fn fragments(&self, payload: u64) -> u64 {
        let per = (self.mtu_bytes.saturating_sub(self.fragment_overhead_bytes)).max(1) as u64;
        payload.div_ceil(per).max(1)
    }

    /// Bytes on the air for a message of `payload` bytes: payload plus a header per fragment.
    pub fn bytes_on_air(&self, payload: u64) -> u64 {
        payload + self.fragments(payload) * self.fragment_overhead_bytes as u64
    }
}

/// Every link of a run resolved, in agent order (the ego's own link is kept
/// so indices match agent indices, though its data never goes on the air).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ResolvedChannel {
    pub links: Vec<ResolvedLink>,
    /// Capacity of a medium all links share, megabits per second.
    pub shared_medium_mbps: Option<f64>,
    /// The medium's changes during the run, in frame order.
    pub medium_schedule: Vec<MediumStep>,
    /// Frames per second: a step's frame starts at its capture time.
    pub frame_rate_hz: f64,
    /// The receiving agent's index.
    pub ego: usize,
}

impl ResolvedChannel {
    /// When frame `frame` is captured, microseconds (as `Scenario::frame_time_us`).
    pub fn frame_time_us(&self, frame: u64) -> f64 {
        (frame as f64 * 1e6 / self.frame_rate_hz).round()
    }
}

impl LinkSpec {
    /// `self` with the fields `over` sets replaced.
    pub fn overridden_by(&self, over: &LinkSpec) -> LinkSpec {
        macro_rules! pick {
            ($($f:ident),*) => { LinkSpec { $($f: over.$f.clone().or_else(|| self.$f.clone())),* } };
        }
        pick!(
            rate_mbps,
            latency_ms,
            jitter,
            loss,
            mtu_bytes,
            fragment_overhead_bytes,
            queue_bytes,
            drop_policy,
            frame_budget_bytes,
            discard_after_ms,
            deadline_ms,
            partial_delivery,
            reorder,
            pose_noise,
            codec,
            zlib_level,
            schedule
        )
    }

    /// Every field, defaults filled in.
    pub fn resolve(&self) -> ResolvedLink {
        ResolvedLink {
            rate_mbps: self.rate_mbps.unwrap_or(27.0),
            latency_ms: self.latency_ms.unwrap_or(10.0),
            jitter: self.jitter.unwrap_or_default(),
            loss: self.loss.unwrap_or_default(),
            mtu_bytes: self.mtu_bytes.unwrap_or(1500),
            fragment_overhead_bytes: self.fragment_overhead_bytes.unwrap_or(52),
            queue_bytes: self.queue_bytes.unwrap_or(16_000_000),
            drop_policy: self.drop_policy.unwrap_or_default(),
            frame_budget_bytes: self.frame_budget_bytes,
            discard_after_ms: self.discard_after_ms,
            deadline_ms: self.deadline_ms.unwrap_or(100.0),
            partial_delivery: self.partial_delivery.unwrap_or(false),
            reorder: self.reorder.unwrap_or(false),
            pose_noise: self.pose_noise.unwrap_or_default(),
            codec: self.codec.clone().unwrap_or_default(),
            zlib_level: self.zlib_level.unwrap_or(6),
            schedule: Vec::new(),
        }
        .with_schedule(self.schedule.as_deref().unwrap_or_default())
    }
}

impl ChannelConfig {
    /// The settings of the link from agent `name`.
    pub fn link_for(&self, name: &str) -> ResolvedLink {
        match self.links.get(name) {
            Some(over) => self.default.overridden_by(over).resolve(),
            None => self.default.resolve(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overrides_replace_only_the_fields_given() {
        let cfg: ChannelConfig = toml::from_str(
            r#"
            [default]
            rate_mbps = 27.0
            latency_ms = 20.0
            codec = ["int8", "lz4"]
            [links.rsu]
            rate_mbps = 6.0
            loss = { kind = "bernoulli", p = 0.1 }
            "#,
        )
        .unwrap();
        let rsu = cfg.link_for("rsu");
        assert_eq!((rsu.rate_mbps, rsu.latency_ms), (6.0, 20.0));
        assert_eq!(rsu.loss, LossModel::Bernoulli { p: 0.1 });
        assert_eq!(rsu.codec, vec![CodecId::Int8, CodecId::Lz4]);
        let car = cfg.link_for("car");
        assert_eq!((car.rate_mbps, car.loss), (27.0, LossModel::None));
        assert_eq!(ChannelConfig::default().link_for("x").deadline_ms, 100.0);
    }

    #[test]
    fn a_schedule_steps_from_the_values_in_effect_and_a_links_own_replaces_the_default() {
        let cfg: ChannelConfig = toml::from_str(
            r#"
            [default]
            rate_mbps = 100.0
            latency_ms = 20.0
            [[default.schedule]]
            from_frame = 30
            rate_mbps = 6.0
            [[default.schedule]]
            from_frame = 60
            latency_ms = 50.0
            [links.rsu]
            schedule = [{ from_frame = 5, loss = { kind = "bernoulli", p = 0.2 } }]
            "#,
        )
        .unwrap();
        let car = cfg.link_for("car");
        assert_eq!(car.schedule.len(), 2);
        assert_eq!((car.schedule[0].rate_mbps, car.schedule[0].latency_ms), (6.0, 20.0));
        assert_eq!(
            (
                car.schedule[1].from_frame,
                car.schedule[1].rate_mbps,
                car.schedule[1].latency_ms
            ),
            (60, 6.0, 50.0)
        );
        let rsu = cfg.link_for("rsu");
        assert_eq!(rsu.schedule.len(), 1, "a link's own schedule replaces the default's");
        assert_eq!(
            (rsu.schedule[0].rate_mbps, rsu.schedule[0].loss),
            (100.0, LossModel::Bernoulli { p: 0.2 })
        );
        assert!(
            toml::from_str::<ChannelConfig>("[[default.schedule]]\nfrom_frame = 1\ncodec = []").is_err(),
            "only physical fields step"
        );
    }

    #[test]
    fn units_are_converted_once() {
        let l = LinkSpec {
            rate_mbps: Some(6.0),
            latency_ms: Some(100.0),
            deadline_ms: Some(150.0004),
            mtu_bytes: Some(1500),
            fragment_overhead_bytes: Some(52),
            ..Default::default()
        }
        .resolve();
        assert_eq!(l.rate_bps(), 6e6);
        assert_eq!(l.latency_us(), 100_000.0);
        // Rounded, not truncated: 150000.4 us.
        assert_eq!(l.deadline_us(), 150_000);
        assert_eq!(
            LinkSpec {
                deadline_ms: Some(0.0015),
                ..Default::default()
            }
            .resolve()
            .deadline_us(),
            2
        );
        assert_eq!((l.fragments(1448), l.fragments(1449)), (1, 2));
        assert_eq!(l.bytes_on_air(10_000), 10_000 + 7 * 52);
        assert_eq!(l.bytes_on_air(0), 52);
    }
}
