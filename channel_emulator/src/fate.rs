//! What happened to a message on its link, and how a fate travels from the
//! channel emulator to the fusion server (a message on the `fate` topic).

use serde::{Deserialize, Serialize};
use wire::{DType, Header, Message, TensorSpec};

/// The tensor of a fate-topic message that holds the outcome (JSON bytes).
pub const OUTCOME_TENSOR: &str = "outcome";

/// Why a frame was skipped: its stage was busy with an earlier one.
pub const COMPUTE_BUSY: &str = "compute busy";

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
    /// Dropped at the sender: queue overflow, over the per-frame byte
    /// budget, or not sent whole by the link's discard timer.
    Dropped,
    /// Corrupt or unauthenticated: failed validation or decoding.
    Rejected,
    /// Never produced: in realtime the sender was still busy with an earlier
    /// frame when this one was due and went on with a newer one (reason
    /// "compute busy").
    Skipped,
}

impl Fate {
    /// Every fate, in report order.
    pub const ALL: [Fate; 6] = [
        Fate::Delivered,
        Fate::Late,
        Fate::Lost,
        Fate::Dropped,
        Fate::Rejected,
        Fate::Skipped,
    ];

    pub fn name(&self) -> &'static str {
        match self {
            Fate::Delivered => "delivered",
            Fate::Late => "late",
            Fate::Lost => "lost",
            Fate::Dropped => "dropped",
            Fate::Rejected => "rejected",
            Fate::Skipped => "skipped",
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

impl Outcome {
    /// Whether this is the fate of a message the sender submitted (not of
    /// one it never sent: it was down, or skipped the frame). Link losses
    /// went on the air; "sender down" never did.
    pub fn was_submitted(&self) -> bool {
        match self.fate {
            Fate::Skipped => false,
            Fate::Lost => self.tx_start_us.is_some(),
            Fate::Delivered | Fate::Late | Fate::Dropped | Fate::Rejected => true,
        }
    }

    /// This outcome as a message on the fate topic: the header names the
    /// sender and frame, one u8 tensor holds the outcome as JSON.
    pub fn to_message(&self, run_id: u64) -> Message {
        let json = serde_json::to_vec(self).expect("outcomes serialise");
        let header = Header::new(
            run_id,
            self.sender as u32,
            self.frame,
            self.capture_time_us,
            wire::Pose::IDENTITY,
        );
        Message::build(
            header,
            0,
            &[(TensorSpec::raw(OUTCOME_TENSOR, DType::U8, &[json.len() as u32]), &json)],
        )
        .expect("a small u8 tensor always fits")
    }

    /// The outcome a validated message carries: `None` for a message without
    /// an outcome tensor (a link message), an error naming what is wrong
    /// when the tensor does not hold an outcome.
    pub fn from_message(m: &Message) -> Option<Result<Outcome, String>> {
        let (_, json) = m.tensor(OUTCOME_TENSOR)?;
        Some(serde_json::from_slice::<Outcome>(json).map_err(|e| format!("fate message: {e}")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_fate_travels_as_a_message_and_back() {
        let mut o = Outcome::unsent(7, 1, 42, Fate::Dropped, "queue overflow", 4_200_000, 4_200_100);
        o.lost_fragments = vec![3, 5];
        let m = o.to_message(0xABC);
        wire::validate(&m.header, &m.payload, Some(0xABC)).unwrap();
        assert_eq!((m.header.sender, m.header.frame), (1, 42));
        assert_eq!(Outcome::from_message(&m), Some(Ok(o)));
        let link = Message::build(Header::new(0xABC, 1, 42, 0, wire::Pose::IDENTITY), 0, &[]).unwrap();
        assert_eq!(Outcome::from_message(&link), None);
        let junk = Message::build(
            Header::new(0xABC, 1, 42, 0, wire::Pose::IDENTITY),
            0,
            &[(TensorSpec::raw(OUTCOME_TENSOR, DType::U8, &[3]), b"{x}")],
        )
        .unwrap();
        assert!(
            Outcome::from_message(&junk)
                .unwrap()
                .unwrap_err()
                .starts_with("fate message: ")
        );
    }
}
