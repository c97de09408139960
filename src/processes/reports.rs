//! An agent's side of the receiver reports (`model.budget_bytes =
//! "auto"`): reads its `report/<i>` stream, checks each report (MAC, replay
//! window, every field, numbered in order), and feeds the sender's
//! [`CellBudget`], which sizes the next frame's BEV cells.

use super::ProcessError;
use agent::budget::CellBudget;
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
    /// Reports taken (the last one's index).
    taken: u64,
    rejected: RejectionCounts,
}

impl ReportReader {
    pub fn new(subscriber: Box<dyn Subscriber>, verifier: Verifier, run_id: u64, budget: CellBudget) -> ReportReader {
        ReportReader {
            subscriber,
            verifier,
            run_id,
            budget,
            taken: 0,
            rejected: RejectionCounts::default(),
        }
    }

    /// Takes reports until the first `until` are in (virtual time: the
    /// orchestrator's count), or, with `None`, every report already here
    /// (realtime: the newest knowledge, whatever has come).
    pub fn take(&mut self, until: Option<u64>) -> Result<(), ProcessError> {
        let deadline = Instant::now() + REPORT_TIMEOUT;
        loop {
            let wait = match until {
                Some(n) if self.taken >= n => return Ok(()),
                Some(n) => {
                    let left = deadline.saturating_duration_since(Instant::now());
                    if left.is_zero() {
                        return Err(ProcessError::Protocol(format!(
                            "{}: {} of {n} receiver reports within {REPORT_TIMEOUT:?}",
                            self.verifier.stream(),
                            self.taken
                        )));
                    }
                    left
                }
                None => Duration::ZERO,
            };
            let Some((_, h, p)) = self.subscriber.receive(wait)? else {
                if until.is_none() {
                    return Ok(());
                }
                continue;
            };
            let stream = self.verifier.stream().name();
            if let Err(why) = self.verifier.check(&h, &p) {
                self.rejected.reject(&stream, &h, &why).map_err(ProcessError::Protocol)?;
                continue;
            }
            // Authentic: from the channel, so a bad one is a fault, not an attack.
            let r = ReceiverReport::from_message(&h, &p, self.run_id)
                .map_err(|e| ProcessError::Protocol(format!("{stream}: {e}")))?;
            if r.index != self.taken + 1 {
                return Err(ProcessError::Protocol(format!(
                    "{stream}: report {} after report {}",
                    r.index, self.taken
                )));
            }
            self.taken = r.index;
            self.budget.on_report(&r);
        }
    }
}
