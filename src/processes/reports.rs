//! An agent's side of the receiver reports (`model.budget_bytes =
//! "auto"`): reads its `report/<i>` stream, checks each report (MAC, replay
//! window, every field, numbered in order), and feeds the sender's
//! [`CellBudget`], which sizes the next frame's BEV cells.
//!
//! Reading and using are separate: [`ReportReader::pump`] takes whatever
//! the transport holds into a queue of checked reports (the agent pumps
//! while it waits for its next command, so the channel never waits on a
//! full report buffer), [`ReportReader::take`] hands the budget exactly
//! the reports a frame may use.

use super::ProcessError;
use agent::budget::CellBudget;
use std::collections::VecDeque;
use std::time::{Duration, Instant};
use transport::Subscriber;
use wire::auth::{RejectionCounts, Verifier};
use wire::report::ReceiverReport;

/// How long an agent waits for a report the orchestrator says was sent.
const REPORT_TIMEOUT: Duration = Duration::from_secs(30);

/// The reports an agent has taken and the budget they feed.
pub struct ReportReader {
    subscriber: Box<dyn Subscriber>,
    verifier: Verifier,
    run_id: u64,
    pub budget: CellBudget,
    /// Checked reports not yet given to the budget, in index order.
    arrived: VecDeque<ReceiverReport>,
    /// Reports given to the budget (the last one's index).
    taken: u64,
    /// Forged or replayed messages on the report stream.
    pub rejected: RejectionCounts,
    /// How long [`Self::take`] waits for a due report.
    timeout: Duration,
}

impl ReportReader {
    pub fn new(subscriber: Box<dyn Subscriber>, verifier: Verifier, run_id: u64, budget: CellBudget) -> ReportReader {
        ReportReader {
            subscriber,
            verifier,
            run_id,
            budget,
            arrived: VecDeque::new(),
            taken: 0,
            rejected: RejectionCounts::default(),
            timeout: REPORT_TIMEOUT,
        }
    }

    /// Moves every report the transport holds into the queue, checked.
    pub fn pump(&mut self) -> Result<(), ProcessError> {
        while self.receive(Duration::ZERO)? {}
        Ok(())
    }

    /// Receives one message within `wait`; an authentic report joins the
    /// queue, anything else is counted. Whether a message came.
    fn receive(&mut self, wait: Duration) -> Result<bool, ProcessError> {
        let Some((_, h, p)) = self.subscriber.receive(wait)? else {
            return Ok(false);
        };
        let stream = self.verifier.stream().name();
        if let Err(why) = self.verifier.check(&h, &p) {
            self.rejected
                .reject(&stream, &h, &why)
                .map_err(ProcessError::Protocol)?;
            return Ok(true);
        }
        // Authentic: from the channel, so a bad one is a fault, not an attack.
        let r = ReceiverReport::from_message(&h, &p, self.run_id)
            .map_err(|e| ProcessError::Protocol(format!("{stream}: {e}")))?;
        let last = self.arrived.back().map_or(self.taken, |b| b.index);
        if r.index != last + 1 {
            return Err(ProcessError::Protocol(format!(
                "{stream}: report {} after report {last}",
                r.index
            )));
        }
        self.arrived.push_back(r);
        Ok(true)
    }

    /// Gives the budget reports until the first `until` are in (virtual
    /// time: the orchestrator's count, waiting for any not yet here), or,
    /// with `None`, every report here (realtime: whatever has come).
    pub fn take(&mut self, until: Option<u64>) -> Result<(), ProcessError> {
        let deadline = Instant::now() + self.timeout;
        let Some(n) = until else {
            self.pump()?;
            while let Some(r) = self.arrived.pop_front() {
                self.use_report(&r);
            }
            return Ok(());
        };
        while self.taken < n {
            match self.arrived.pop_front() {
                Some(r) => self.use_report(&r),
                None => {
                    let left = deadline.saturating_duration_since(Instant::now());
                    if left.is_zero() {
                        return Err(ProcessError::Protocol(format!(
                            "{}: {} of {n} receiver reports within {:?}",
                            self.verifier.stream(),
                            self.taken,
                            self.timeout
                        )));
                    }
                    self.receive(left)?;
                }
            }
        }
        Ok(())
    }

    fn use_report(&mut self, r: &ReceiverReport) {
        self.taken = r.index;
        self.budget.on_report(r);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use agent::budget::BudgetConfig;
    use wire::auth::{RunSecret, Sealer, Stream};
    use wire::report::ReportTotals;

    /// A subscriber over messages queued in memory.
    struct Queued(VecDeque<(wire::Header, Vec<u8>)>);

    impl Subscriber for Queued {
        fn receive_with(
            &mut self,
            _timeout: Duration,
            on_message: &mut dyn FnMut(usize, &wire::Header, &[u8]),
        ) -> Result<bool, transport::TransportError> {
            Ok(self.0.pop_front().map(|(h, p)| on_message(0, &h, &p)).is_some())
        }
    }

    fn report(index: u64) -> ReceiverReport {
        ReceiverReport {
            index,
            frame: index - 1,
            on_time: true,
            bytes_on_air: 16_000,
            queue_delay_us: 0,
            transmit_us: 21_333,
            latency_us: Some(31_333),
            totals: ReportTotals {
                on_time: index,
                ..Default::default()
            },
        }
    }

    #[test]
    fn reports_are_checked_queued_and_given_to_the_budget_only_when_due() {
        let secret = RunSecret::from_bytes([3; 32]);
        let (run, stream) = (9, Stream::Report(1));
        let mut sealer = Sealer::new(secret.stream_key(run, stream));
        let mut forger = Sealer::new(RunSecret::from_bytes([4; 32]).stream_key(run, stream));
        let mut queue = VecDeque::new();
        for i in 1..=3 {
            let mut m = report(i).to_message(run, 1, 0);
            sealer.seal(&mut m.header, &m.payload);
            queue.push_back((m.header, m.payload));
            if i == 1 {
                let mut f = report(2).to_message(run, 1, 0);
                forger.seal(&mut f.header, &f.payload);
                queue.push_back((f.header, f.payload));
            }
        }
        let cfg = BudgetConfig {
            deadline_us: 100_000.0,
            margin: 0.8,
            min_bytes: 100,
            max_bytes: 1_000_000,
            first_bytes: 5_000,
        };
        let mut reader = ReportReader::new(
            Box::new(Queued(queue)),
            Verifier::new(stream, secret.stream_key(run, stream), run),
            run,
            CellBudget::new(cfg, 0),
        );
        // Pumping reads everything but gives the budget nothing.
        reader.pump().unwrap();
        assert_eq!(reader.budget.cell_bytes(), 5_000);
        assert_eq!(reader.rejected.total, 1, "the forgery is counted");
        // The first report only: 0.75 bytes/us over (80 - 10) ms.
        reader.take(Some(1)).unwrap();
        assert_eq!((reader.taken, reader.arrived.len()), (1, 2));
        assert_eq!(reader.budget.cell_bytes(), 52_500);
        reader.take(None).unwrap();
        assert_eq!((reader.taken, reader.arrived.len()), (3, 0));
        // Waiting for a report that never comes is an error naming the stream.
        reader.timeout = Duration::from_millis(50);
        let e = reader.take(Some(4)).unwrap_err().to_string();
        assert!(e.starts_with("report/1: 3 of 4 receiver reports"), "{e}");
    }
}
