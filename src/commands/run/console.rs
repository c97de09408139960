//! What a person sees of a run on the terminal: a progress bar while frames
//! tick (or, with `--verbose`, one line per frame) on stderr, and at the end
//! a short summary on stdout: accuracy next to the ego alone, bytes on the
//! air, fates per link, latency, and the files written.

use super::RunOutcome;
use super::drive::RunEvent;
use indicatif::{ProgressBar, ProgressStyle};
use std::fmt::Write as _;

/// The run's progress display.
pub struct Console {
    bar: Option<ProgressBar>,
}

impl Console {
    /// A progress bar, or plain lines with `verbose`.
    pub fn new(verbose: bool) -> Console {
        let bar = (!verbose).then(|| {
            ProgressBar::new(0).with_style(
                ProgressStyle::with_template("run [{bar:30}] {pos}/{len} frames {per_sec} {msg}")
                    .expect("static template"),
            )
        });
        Console { bar }
    }

    /// Takes one event of the run.
    pub fn on_event(&mut self, e: RunEvent) {
        match (&self.bar, e) {
            (Some(bar), RunEvent::Frame { frame, frames, .. }) => {
                bar.set_length(frames);
                bar.set_position(frame + 1);
            }
            (None, RunEvent::Frame { line: Some(line), .. }) => eprintln!("{line}"),
            (None, RunEvent::Frame { line: None, .. }) => {}
            // Shown even where the bar is hidden (stderr not a terminal).
            (Some(bar), RunEvent::Note(line)) => bar.suspend(|| eprintln!("{line}")),
            (None, RunEvent::Note(line)) => eprintln!("{line}"),
        }
    }

    /// Clears the bar.
    pub fn finish(&self) {
        if let Some(bar) = &self.bar {
            bar.finish_and_clear();
        }
    }
}

fn kb(bytes: f64) -> String {
    if bytes >= 1e6 {
        format!("{:.2} MB", bytes / 1e6)
    } else {
        format!("{:.1} KB", bytes / 1e3)
    }
}

/// The end-of-run summary.
pub fn summary(o: &RunOutcome) -> String {
    let r = &o.report;
    let mut s = String::new();
    let ego = r.ego_name().to_string();
    let _ = writeln!(
        s,
        "{} frames, {} over {} ({} time)",
        r.frames,
        r.scenario.world.layout.name(),
        r.transport,
        r.time_mode.name()
    );
    match &r.detection {
        Some(d) => {
            let _ = writeln!(
                s,
                "{:<14} AP30 {:.3}  AP50 {:.3}  AP70 {:.3}  ({} frames, {} ground-truth vehicles)",
                d.arch.name(),
                d.ap.ap30,
                d.ap.ap50,
                d.ap.ap70,
                d.ap.frames,
                d.ap.num_gt
            );
            if let Some(st) = &d.streaming {
                let _ = writeln!(
                    s,
                    "{:<14} AP30 {:.3}  AP50 {:.3}  AP70 {:.3}  (every frame vs the newest output ready when it was due; {} frames with none, outputs {:.0} ms old on average)",
                    "streaming", st.ap.ap30, st.ap.ap50, st.ap.ap70, st.frames_without_output, st.mean_age_ms
                );
                if let Some(f) = &st.forecast_ap {
                    let _ = writeln!(
                        s,
                        "{:<14} AP30 {:.3}  AP50 {:.3}  AP70 {:.3}  (the same outputs, each object moved on to the frame's time with its velocity between the last two outputs)",
                        "forecast", f.ap30, f.ap50, f.ap70
                    );
                }
            }
            if let Some(alone) = &d.ego_alone {
                let _ = writeln!(
                    s,
                    "{:<14} AP30 {:.3}  AP50 {:.3}  AP70 {:.3}  (same frames, the ego's own LiDAR)",
                    "ego alone", alone.ap30, alone.ap50, alone.ap70
                );
            }
            if d.fallback_frames > 0 {
                let _ = writeln!(
                    s,
                    "  the single-agent fallback stood in on {} frames (no partner arrived)",
                    d.fallback_frames
                );
            }
            if !d.undecodable.is_empty() {
                let _ = writeln!(s, "  {} delivered messages could not be decoded", d.undecodable.len());
            }
        }
        None => {
            let _ = writeln!(s, "no detector (model.detector = \"none\"): ledger and bytes only");
        }
    }
    let b = &r.bytes_on_air;
    let _ = writeln!(
        s,
        "on the air     {} per frame ({:.3} Mb), {:.1} Mb/s achieved",
        kb(b.per_frame),
        b.mbit_per_frame,
        b.throughput_mbps
    );
    for (link, c) in &r.ledger.per_link {
        if *link == ego {
            continue;
        }
        // Both maps come from the ledger's per-link summary, so they share keys.
        let lat = r.latency_ms.per_link.get(link).copied().unwrap_or_default();
        let _ = writeln!(
            s,
            "link {:<9} {} delivered, {} late, {} lost, {} dropped, {} rejected; latency p50 {:.1} ms, p95 {:.1} ms",
            link, c.delivered, c.late, c.lost, c.dropped, c.rejected, lat.p50_ms, lat.p95_ms
        );
    }
    for seg in &r.segments {
        let ap = |a: &Option<perception::ap::ApBlock>| a.map_or("-".to_string(), |a| format!("{:.3}", a.ap50));
        let _ = writeln!(
            s,
            "frames {:>4}..{:<4} {:.0}% of partner messages on time ({} from frame {}), AP50 {} (ego alone {})",
            seg.from_frame,
            seg.to_frame,
            100.0 * seg.on_time_share,
            seg.on_time_share_settled
                .map_or("-".to_string(), |x| format!("{:.0}%", 100.0 * x)),
            seg.from_frame + fusion_server::segments::SETTLE_FRAMES,
            ap(&seg.ap),
            ap(&seg.ego_alone)
        );
    }
    let c = &o.compute;
    for (name, a) in &c.agents {
        let skipped = r.ledger.per_link.get(name).map_or(0, |l| l.skipped);
        let _ = writeln!(
            s,
            "agent {:<8} busy p50 {:.1} ms, p95 {:.1} ms per frame (sensor simulation {:.1}, encoding {:.1}){}",
            name,
            a.busy.p50_ms,
            a.busy.p95_ms,
            a.capture.p50_ms,
            a.encode.p50_ms,
            if skipped > 0 {
                format!("; skipped {skipped} frames (compute busy)")
            } else {
                String::new()
            }
        );
    }
    if c.fusion.detect.count > 0 {
        let _ = writeln!(
            s,
            "fusion server  p50 {:.1} ms, p95 {:.1} ms per frame (decode, fuse, detect){}",
            c.fusion.detect.p50_ms,
            c.fusion.detect.p95_ms,
            if c.fusion.skipped > 0 {
                format!("; skipped {} frames (compute busy)", c.fusion.skipped)
            } else {
                String::new()
            }
        );
    }
    if c.fusion.reserve.count > 0 && (c.fusion.reserve.p50_ms > 0.0 || c.fusion.partners_after_cutoff > 0) {
        let stale_ms = r.scenario.model.staleness_ms();
        let _ = writeln!(
            s,
            "               reserved p50 {:.1} ms of the deadline for its own work (waiting for partners until then at most); {} partner messages came after that{}",
            c.fusion.reserve.p50_ms,
            c.fusion.partners_after_cutoff,
            match (c.fusion.partners_after_cutoff > 0, stale_ms > 0.0) {
                (true, false) => format!(
                    " (unused with model.max_staleness_ms = 0; {:.0} fuses each with the next frame)",
                    sim::scenario::REALTIME_STALENESS_PERIODS * c.frame_period_ms
                ),
                (true, true) => format!(" (fused with a later frame: model.max_staleness_ms = {stale_ms:.0})"),
                (false, _) => String::new(),
            }
        );
    }
    let l = &c.limiting_stage;
    let _ = writeln!(
        s,
        "slowest stage  {} at {:.1} ms per frame: {} the {:.0} ms frame period",
        l.stage,
        l.p50_ms,
        if l.limits_frame_rate { "over" } else { "within" },
        c.frame_period_ms
    );
    for d in &r.agents_down {
        let _ = writeln!(
            s,
            "agent {} went down from frame {} ({})",
            d.agent, d.from_frame, d.status
        );
    }
    if r.interrupted {
        let _ = writeln!(s, "interrupted: the report covers the frames run so far");
    }
    let _ = writeln!(s, "wrote");
    let arch = r.detection.as_ref().map_or("", |d| d.arch.name());
    for p in &o.written {
        let legend = match p.extension().and_then(|e| e.to_str()) {
            Some("png") => {
                format!("  (the frame where {arch} gained most: green ground truth, blue the ego alone, red {arch})")
            }
            _ => String::new(),
        };
        let _ = writeln!(s, "  {}{legend}", p.display());
    }
    s
}
