//! Seeded random streams.
//!
//! Every random draw in the simulator comes from a stream derived from the
//! world seed plus a tag naming what the stream is for (layout, a lane's traffic,
//! one sensor's noise in one frame, ...). Streams are independent of each other
//! and of the order in which they are created, so any process can regenerate
//! exactly the draws another process made.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// The generator used everywhere in the simulator.
pub type SimRng = ChaCha8Rng;

/// What a stream is for; the discriminant keeps streams of different purposes apart.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stream {
    /// Static layout: buildings and roadside objects.
    Layout,
    /// Traffic of one lane (its vehicles, gaps, speeds).
    Lane(u32),
    /// Noise of one sensor of one agent in one frame.
    SensorNoise { agent: u32, sensor: u32, frame: u64 },
    /// A channel link's own draws (loss, jitter), in message order.
    Link(u32),
    /// Pose noise on one sender's message of one frame.
    PoseNoise { sender: u32, frame: u64 },
}

/// One round of SplitMix64: a fast, well-mixing bijection on u64.
fn splitmix64(z: u64) -> u64 {
    mix64(z.wrapping_add(0x9E37_79B9_7F4A_7C15))
}

/// SplitMix64's output finaliser alone: a bijection on u64 that spreads
/// every input bit over the output (used to derive seeds from seeds).
pub fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Creates the generator for `stream` under world seed `seed`.
pub fn stream_rng(seed: u64, stream: Stream) -> SimRng {
    let words: [u64; 4] = match stream {
        Stream::Layout => [1, 0, 0, 0],
        Stream::Lane(lane) => [2, lane as u64, 0, 0],
        Stream::SensorNoise { agent, sensor, frame } => [3, agent as u64, sensor as u64, frame],
        Stream::Link(link) => [4, link as u64, 0, 0],
        Stream::PoseNoise { sender, frame } => [5, sender as u64, frame, 0],
    };
    let mut h = splitmix64(seed);
    for w in words {
        h = splitmix64(h ^ w);
    }
    SimRng::seed_from_u64(h)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let a: u64 = stream_rng(7, Stream::Lane(3)).random();
        let b: u64 = stream_rng(7, Stream::Lane(3)).random();
        let c: u64 = stream_rng(7, Stream::Lane(4)).random();
        let d: u64 = stream_rng(8, Stream::Lane(3)).random();
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert_ne!(a, d);
        let n1: u64 = stream_rng(
            7,
            Stream::SensorNoise {
                agent: 0,
                sensor: 1,
                frame: 0,
            },
        )
        .random();
        let n2: u64 = stream_rng(
            7,
            Stream::SensorNoise {
                agent: 1,
                sensor: 0,
                frame: 0,
            },
        )
        .random();
        assert_ne!(n1, n2);
    }
}
