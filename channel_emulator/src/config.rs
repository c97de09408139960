//! Turns a scenario's resolved link settings into the link model's
//! parameters and the codec chain.

use crate::codec::Chain;
use crate::link::LinkParams;
use sim::scenario::channel::{CodecName, ResolvedLink};
use wire::CodecId;

/// Link-model parameters of a resolved link.
pub fn link_params(l: &ResolvedLink) -> LinkParams {
    LinkParams {
        rate_bps: l.rate_mbps * 1e6,
        latency_us: l.latency_ms * 1e3,
        jitter: l.jitter,
        loss: l.loss,
        mtu_bytes: l.mtu_bytes,
        fragment_overhead_bytes: l.fragment_overhead_bytes,
        queue_bytes: l.queue_bytes,
        drop_policy: l.drop_policy,
        frame_budget_bytes: l.frame_budget_bytes,
        deadline_us: (l.deadline_ms * 1e3).round() as u64,
        partial_delivery: l.partial_delivery,
        reorder: l.reorder,
    }
}

/// The codec chain of a resolved link.
pub fn codec_chain(l: &ResolvedLink) -> Chain {
    Chain {
        stages: l
            .codec
            .iter()
            .map(|c| match c {
                CodecName::F16 => CodecId::F16,
                CodecName::Int8 => CodecId::Int8,
                CodecName::Lz4 => CodecId::Lz4,
                CodecName::Zlib => CodecId::Zlib,
                CodecName::Autoencoder => CodecId::Autoencoder,
            })
            .collect(),
        zlib_level: l.zlib_level,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use sim::scenario::channel::LinkSpec;

    #[test]
    fn units_are_converted() {
        let l = LinkSpec {
            rate_mbps: Some(6.0),
            latency_ms: Some(100.0),
            codec: Some(vec![CodecName::Int8, CodecName::Lz4]),
            ..Default::default()
        }
        .resolve();
        let p = link_params(&l);
        assert_eq!(p.rate_bps, 6e6);
        assert_eq!(p.latency_us, 100_000.0);
        assert_eq!(p.deadline_us, 100_000);
        assert_eq!(codec_chain(&l).stages, vec![CodecId::Int8, CodecId::Lz4]);
    }
}
