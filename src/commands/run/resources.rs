//! Resident memory and open file descriptors of every process of a run,
//! sampled once a second while it runs (for soak runs: a leak shows as a
//! curve that keeps rising after warm-up). Written to run.json.

use serde::Serialize;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// How often the processes are looked at.
const EVERY: Duration = Duration::from_secs(1);

/// One look at one process.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Sample {
    pub t_s: f64,
    pub rss_bytes: u64,
    pub fds: u64,
}

/// Every look at one process, with what a reader asks first.
#[derive(Debug, Clone, Serialize)]
pub struct ProcessResources {
    pub process: String,
    pub pid: u32,
    pub samples: Vec<Sample>,
    /// The samples of the second half of the run (after warm-up): RSS and
    /// descriptors at its start, highest and at its end.
    pub second_half: Option<Half>,
}

#[derive(Debug, Clone, Copy, Serialize)]
pub struct Half {
    pub rss_first_bytes: u64,
    pub rss_max_bytes: u64,
    pub rss_last_bytes: u64,
    pub fds_first: u64,
    pub fds_max: u64,
    pub fds_last: u64,
}

/// Resident memory of process `pid` (VmRSS), bytes.
fn rss_bytes(pid: u32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let kb: u64 = s
        .lines()
        .find(|l| l.starts_with("VmRSS:"))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()?;
    Some(kb * 1024)
}

/// Open file descriptors of process `pid`.
fn fds(pid: u32) -> Option<u64> {
    Some(std::fs::read_dir(format!("/proc/{pid}/fd")).ok()?.count() as u64)
}

/// Samples `(name, pid)` on a thread of its own until stopped.
pub struct Sampler {
    stop: Arc<AtomicBool>,
    thread: std::thread::JoinHandle<Vec<ProcessResources>>,
}

impl Sampler {
    pub fn start(processes: Vec<(String, u32)>) -> Sampler {
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let thread = std::thread::spawn(move || {
            let started = Instant::now();
            let mut all: Vec<ProcessResources> = processes
                .into_iter()
                .map(|(process, pid)| ProcessResources {
                    process,
                    pid,
                    samples: Vec::new(),
                    second_half: None,
                })
                .collect();
            while !flag.load(Ordering::Relaxed) {
                let t_s = started.elapsed().as_secs_f64();
                for p in &mut all {
                    if let (Some(rss_bytes), Some(fds)) = (rss_bytes(p.pid), fds(p.pid)) {
                        p.samples.push(Sample { t_s, rss_bytes, fds });
                    }
                }
                // Sleep in short steps so stopping is prompt.
                let next = started + EVERY.mul_f64((t_s / EVERY.as_secs_f64()).floor() + 1.0);
                while !flag.load(Ordering::Relaxed) && Instant::now() < next {
                    std::thread::sleep(Duration::from_millis(20));
                }
            }
            for p in &mut all {
                p.second_half = half(&p.samples[p.samples.len() / 2..]);
            }
            all
        });
        Sampler { stop, thread }
    }

    /// Stops sampling and returns what was seen.
    pub fn finish(self) -> Vec<ProcessResources> {
        self.stop.store(true, Ordering::Relaxed);
        self.thread.join().unwrap_or_default()
    }
}

fn half(s: &[Sample]) -> Option<Half> {
    let (first, last) = (s.first()?, s.last()?);
    Some(Half {
        rss_first_bytes: first.rss_bytes,
        rss_max_bytes: s.iter().map(|x| x.rss_bytes).max()?,
        rss_last_bytes: last.rss_bytes,
        fds_first: first.fds,
        fds_max: s.iter().map(|x| x.fds).max()?,
        fds_last: last.fds,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn this_process_is_sampled_and_summarised() {
        let sampler = Sampler::start(vec![("me".into(), std::process::id())]);
        std::thread::sleep(Duration::from_millis(1100));
        let got = sampler.finish();
        assert_eq!(got.len(), 1);
        assert!(got[0].samples.len() >= 2, "{:?}", got[0].samples);
        let h = got[0].second_half.unwrap();
        assert!(h.rss_max_bytes >= h.rss_first_bytes && h.rss_first_bytes > 1 << 20);
        assert!(h.fds_first >= 3, "stdin, stdout, stderr at least");
    }
}
