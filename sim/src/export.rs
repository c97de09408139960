//! Writes one frame to disk for people to look at and tools to read: camera
//! PNGs per agent and camera (optionally depth), a bird's-eye-view PNG and
//! `gt.json`.

use crate::capture::Simulator;
use crate::frame_truth::FrameTruth;
use crate::viz::{BevView, PngError, draw_bev, write_depth_png, write_rgb_png};
use std::path::{Path, PathBuf};

/// What to write besides the defaults.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExportOptions {
    /// Half the side of the BEV picture, metres.
    pub bev_half_extent_m: f64,
    /// Also write 16-bit depth PNGs (millimetres).
    pub depth: bool,
}

impl Default for ExportOptions {
    fn default() -> Self {
        ExportOptions {
            bev_half_extent_m: 60.0,
            depth: false,
        }
    }
}

/// Counts for the one-line summary of a frame.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameSummary {
    pub frame: u64,
    pub vehicles: usize,
    pub evaluable: usize,
    pub distractors: usize,
    pub points: usize,
    pub images: usize,
    pub dir: PathBuf,
}

impl std::fmt::Display for FrameSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "frame {:>5}: {} vehicles ({} seen), {} distractors, {} LiDAR points, {} images -> {}",
            self.frame,
            self.vehicles,
            self.evaluable,
            self.distractors,
            self.points,
            self.images,
            self.dir.display()
        )
    }
}

/// A frame could not be written.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Png(#[from] PngError),
}

/// Directory of frame `frame` under `out`.
pub fn frame_dir(out: &Path, frame: u64) -> PathBuf {
    out.join(format!("frame_{frame:06}"))
}

/// Simulates `frame` and writes its files under `out/frame_NNNNNN/`.
pub fn export_frame(
    sim: &Simulator,
    frame: u64,
    out: &Path,
    opts: &ExportOptions,
) -> Result<FrameSummary, ExportError> {
    let scenario = sim.scenario();
    let dir = frame_dir(out, frame);
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| ExportError::Io { path, source }
    };
    std::fs::create_dir_all(&dir).map_err(io(&dir))?;
    let wf = sim.frame(frame);
    let captures = sim.capture_all(&wf);
    let truth = FrameTruth::new(scenario, &wf, &captures);
    let mut images = 0;
    for cap in &captures {
        let agent = &scenario.agents[cap.agent].name;
        for cam in &cap.cameras {
            let Some(img) = &cam.image else { continue };
            write_rgb_png(
                &dir.join(format!("{agent}_{}.png", cam.name)),
                img.width,
                img.height,
                &img.rgb,
            )?;
            if opts.depth {
                write_depth_png(
                    &dir.join(format!("{agent}_{}_depth.png", cam.name)),
                    img.width,
                    img.height,
                    &img.depth,
                )?;
            }
            images += 1;
        }
    }
    let view = BevView {
        agent: scenario.ego_index(),
        half_extent_m: opts.bev_half_extent_m,
        pixels_per_m: 6.0,
    };
    let bev = draw_bev(&view, scenario, sim.world().roads(), &wf, &captures, &truth);
    write_rgb_png(&dir.join("bev.png"), bev.width, bev.height, &bev.rgb)?;
    let gt_path = dir.join("gt.json");
    let json = serde_json::to_vec_pretty(&truth).expect("ground truth serialises");
    std::fs::write(&gt_path, json).map_err(io(&gt_path))?;
    let (vehicles, evaluable) = truth.vehicle_counts();
    Ok(FrameSummary {
        frame,
        vehicles,
        evaluable,
        distractors: wf.objects.iter().filter(|o| o.class.is_distractor()).count(),
        points: captures
            .iter()
            .filter_map(|c| c.lidar.as_ref())
            .map(|l| l.cloud.len())
            .sum(),
        images,
        dir,
    })
}
