//! The receiver report: what the channel tells a sender about one of its
//! messages once that message's fate is known (the idea of RTCP's receiver
//! reports, per message rather than per interval). It travels on the
//! sender's own `report/<i>` stream, sealed like any other message, and
//! feeds the sender's budget controller (`agent::budget`).
//!
//! On the wire: a header (sender = the reported sender, frame = the
//! reported frame) and one u8 tensor `report` of [`REPORT_BYTES`] bytes,
//! twelve little-endian u64 fields in the order of [`ReceiverReport`]'s
//! fields, the totals' in theirs (`latency_us` `u64::MAX` when none). A receiver checks the MAC
//! first, then [`ReceiverReport::from_message`] checks every field.

use crate::{DType, Header, Message, TensorSpec, WireError};

/// The report tensor's name.
pub const REPORT_TENSOR: &str = "report";

/// Bytes of the report tensor: twelve u64 fields.
pub const REPORT_BYTES: usize = 12 * 8;

/// Messages of one sender whose fate the channel has reported, by outcome.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ReportTotals {
    /// Arrived by the deadline.
    pub on_time: u64,
    /// Arrived after it.
    pub late: u64,
    /// Lost on the link (a fragment, or the header).
    pub lost: u64,
    /// Dropped at the sender: queue overflow, per-frame budget, discard timer.
    pub dropped: u64,
    /// Refused by the channel (malformed).
    pub rejected: u64,
}

impl ReportTotals {
    /// Every message counted, `None` on overflow (a lie).
    pub fn sum(&self) -> Option<u64> {
        [self.late, self.lost, self.dropped, self.rejected]
            .iter()
            .try_fold(self.on_time, |acc, &x| acc.checked_add(x))
    }
}

/// What the receiver reports about one message of this sender.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReceiverReport {
    /// 1 for the first report to this sender, then one more per report:
    /// a sender knows it has seen the first n.
    pub index: u64,
    pub frame: u64,
    /// Arrived by the deadline.
    pub on_time: bool,
    /// Bytes it put on the air (for a message discarded mid-transmission,
    /// the bytes sent until then; 0 if it never went out).
    pub bytes_on_air: u64,
    /// Waiting in the sender's queue before its transmission began, microseconds.
    pub queue_delay_us: u64,
    /// Its transmission, first bit to last (or to the discard), microseconds;
    /// 0 if it never went out.
    pub transmit_us: u64,
    /// Capture to arrival at the receiver, microseconds (None: it never arrived).
    pub latency_us: Option<u64>,
    /// Every report to this sender so far, this one included.
    pub totals: ReportTotals,
}

/// Why bytes on a report stream are not a report.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ReportError {
    #[error(transparent)]
    Wire(#[from] WireError),
    #[error("no `report` tensor of {REPORT_BYTES} u8 bytes")]
    Shape,
    #[error("report field {field}: {reason}")]
    Field { field: &'static str, reason: &'static str },
}

impl ReceiverReport {
    /// The report as a message of run `run_id` to `sender`, stamped with
    /// the reported message's capture time.
    pub fn to_message(&self, run_id: u64, sender: u32, capture_time_us: u64) -> Message {
        let fields = [
            self.index,
            self.frame,
            self.on_time as u64,
            self.bytes_on_air,
            self.queue_delay_us,
            self.transmit_us,
            self.latency_us.unwrap_or(u64::MAX),
            self.totals.on_time,
            self.totals.late,
            self.totals.lost,
            self.totals.dropped,
            self.totals.rejected,
        ];
        let bytes: Vec<u8> = fields.iter().flat_map(|v| v.to_le_bytes()).collect();
        let header = Header::new(run_id, sender, self.frame, capture_time_us, crate::Pose::IDENTITY);
        Message::build(
            header,
            0,
            &[(
                TensorSpec::raw(REPORT_TENSOR, DType::U8, &[REPORT_BYTES as u32]),
                &bytes,
            )],
        )
        .expect("a fixed 96-byte tensor always fits")
    }

    /// The report an authenticated message carries, every field checked:
    /// the structure (`crate::validate`), one tensor of exactly
    /// [`REPORT_BYTES`] u8, the frame the header names, a flag that is 0 or
    /// 1, a latency exactly when the message arrived, totals that count
    /// this report.
    pub fn from_message(header: &Header, payload: &[u8], run_id: u64) -> Result<ReceiverReport, ReportError> {
        crate::validate(header, payload, Some(run_id))?;
        let [desc] = header.tensors() else {
            return Err(ReportError::Shape);
        };
        if desc.name_str() != Some(REPORT_TENSOR)
            || desc.dtype != DType::U8 as u8
            || desc.ndim != 1
            || desc.len != REPORT_BYTES as u64
            || !desc.codecs.iter().all(|&c| c == 0)
        {
            return Err(ReportError::Shape);
        }
        // In range: `validate` checked every tensor lies inside the payload.
        let bytes = &payload[desc.offset as usize..][..REPORT_BYTES];
        let f = |i: usize| u64::from_le_bytes(bytes[8 * i..8 * i + 8].try_into().expect("8 bytes"));
        let bad = |field, reason| Err(ReportError::Field { field, reason });
        let on_time = match f(2) {
            0 => false,
            1 => true,
            _ => return bad("on_time", "not 0 or 1"),
        };
        let latency_us = (f(6) != u64::MAX).then(|| f(6));
        let r = ReceiverReport {
            index: f(0),
            frame: f(1),
            on_time,
            bytes_on_air: f(3),
            queue_delay_us: f(4),
            transmit_us: f(5),
            latency_us,
            totals: ReportTotals {
                on_time: f(7),
                late: f(8),
                lost: f(9),
                dropped: f(10),
                rejected: f(11),
            },
        };
        if r.frame != header.frame {
            return bad("frame", "differs from the header's");
        }
        if r.index == 0 {
            return bad("index", "reports count from 1");
        }
        if on_time && latency_us.is_none() {
            return bad("latency_us", "missing for a message on time");
        }
        if r.totals.sum() != Some(r.index) {
            return bad("totals", "do not add up to the report's index");
        }
        Ok(r)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report() -> ReceiverReport {
        ReceiverReport {
            index: 3,
            frame: 41,
            on_time: true,
            bytes_on_air: 61_234,
            queue_delay_us: 1_200,
            transmit_us: 18_000,
            latency_us: Some(29_500),
            totals: ReportTotals {
                on_time: 2,
                late: 0,
                lost: 0,
                dropped: 1,
                rejected: 0,
            },
        }
    }

    #[test]
    fn a_report_travels_as_a_message_and_back() {
        let m = report().to_message(0xABC, 1, 4_100_000);
        assert_eq!((m.header.sender, m.header.frame), (1, 41));
        assert_eq!(ReceiverReport::from_message(&m.header, &m.payload, 0xABC), Ok(report()));
        let lost = ReceiverReport {
            on_time: false,
            latency_us: None,
            ..report()
        };
        let m = lost.to_message(0xABC, 1, 0);
        assert_eq!(ReceiverReport::from_message(&m.header, &m.payload, 0xABC), Ok(lost));
    }

    /// The report message with its fields replaced by `fields`.
    fn with_fields(fields: [u64; 12]) -> Message {
        let mut m = report().to_message(0xABC, 1, 0);
        let bytes: Vec<u8> = fields.iter().flat_map(|v| v.to_le_bytes()).collect();
        let at = m.header.tensors()[0].offset as usize;
        m.payload[at..at + REPORT_BYTES].copy_from_slice(&bytes);
        m
    }

    #[test]
    fn lies_in_a_report_are_named() {
        let good = [3, 41, 1, 61_234, 1_200, 18_000, 29_500, 2, 0, 0, 1, 0];
        let field = |fields: [u64; 12]| {
            let m = with_fields(fields);
            match ReceiverReport::from_message(&m.header, &m.payload, 0xABC) {
                Err(ReportError::Field { field, .. }) => field,
                other => panic!("{other:?}"),
            }
        };
        let mut f = good;
        f[2] = 7;
        assert_eq!(field(f), "on_time");
        let mut f = good;
        f[1] = 40;
        assert_eq!(field(f), "frame");
        let mut f = good;
        f[6] = u64::MAX;
        assert_eq!(field(f), "latency_us");
        let mut f = good;
        f[10] = u64::MAX;
        assert_eq!(field(f), "totals", "an overflowing sum is refused, not wrapped");
        let mut f = good;
        f[0] = 0;
        f[7] = 0;
        f[10] = 0;
        assert_eq!(field(f), "index");
        // Another run's report, or another shape, is not a report.
        let m = report().to_message(0xABC, 1, 0);
        assert!(matches!(
            ReceiverReport::from_message(&m.header, &m.payload, 0xDEF),
            Err(ReportError::Wire(WireError::WrongRun { .. }))
        ));
        let other = Message::build(
            Header::new(0xABC, 1, 41, 0, crate::Pose::IDENTITY),
            0,
            &[(TensorSpec::raw(REPORT_TENSOR, DType::U8, &[8]), &[0u8; 8])],
        )
        .unwrap();
        assert_eq!(
            ReceiverReport::from_message(&other.header, &other.payload, 0xABC),
            Err(ReportError::Shape)
        );
    }
}
