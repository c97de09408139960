//! What happened to a message on its link.

use serde::{Deserialize, Serialize};

/// The one fate every (sender, frame) message gets.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Fate {
    /// Arrived by capture time + deadline.
    Delivered,
    /// Arrived after the deadline; still forwarded for stale use.
    Late,
    /// A fragment was lost (or the sender was down).
    Lost,
    /// Dropped at the sender: queue overflow or over the per-frame byte budget.
    Dropped,
    /// Corrupt or unauthenticated: failed validation or decoding.
    Rejected,
}

impl Fate {
    /// Every fate, in report order.
    pub const ALL: [Fate; 5] = [Fate::Delivered, Fate::Late, Fate::Lost, Fate::Dropped, Fate::Rejected];

    pub fn name(&self) -> &'static str {
        match self {
            Fate::Delivered => "delivered",
            Fate::Late => "late",
            Fate::Lost => "lost",
            Fate::Dropped => "dropped",
            Fate::Rejected => "rejected",
        }
    }

    /// Whether the receiver gets the message's bytes.
    pub fn arrives(&self) -> bool {
        matches!(self, Fate::Delivered | Fate::Late)
    }
}

/// A message's fate with its timing and cost.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Outcome {
    /// Submission order, unique per emulator.
    pub seq: u64,
    pub sender: usize,
    pub frame: u64,
    pub fate: Fate,
    /// Why, for anything but delivered (e.g. "queue overflow", "fragment 3 of 6 lost").
    pub reason: Option<String>,
    pub capture_time_us: u64,
    pub submit_time_us: u64,
    /// Bytes that went on the air (0 for messages dropped before sending).
    pub bytes_on_air: u64,
    /// Time spent waiting for the link, microseconds.
    pub queue_delay_us: u64,
    /// When the message reached the receiver (delivered and late only).
    pub arrival_time_us: Option<u64>,
    /// arrival - capture, microseconds (delivered and late only).
    pub total_latency_us: Option<u64>,
    /// The message arrived with some fragments missing (partial delivery enabled).
    pub partial: bool,
    /// When its transmission started and ended on the link (messages that went on the air).
    #[serde(default)]
    pub tx_start_us: Option<u64>,
    #[serde(default)]
    pub tx_end_us: Option<u64>,
    /// Indices of the fragments lost from a partially delivered message.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub lost_fragments: Vec<u32>,
}

impl Outcome {
    /// An outcome decided without the message going on the air (rejected,
    /// dropped, sender down) or delivered locally: no bytes on air, no
    /// queueing, no transmission times.
    pub fn unsent(
        seq: u64,
        sender: usize,
        frame: u64,
        fate: Fate,
        reason: &str,
        capture_time_us: u64,
        submit_time_us: u64,
    ) -> Outcome {
        Outcome {
            seq,
            sender,
            frame,
            fate,
            reason: Some(reason.to_string()),
            capture_time_us,
            submit_time_us,
            bytes_on_air: 0,
            queue_delay_us: 0,
            arrival_time_us: None,
            total_latency_us: None,
            partial: false,
            tx_start_us: None,
            tx_end_us: None,
            lost_fragments: Vec::new(),
        }
    }
}
