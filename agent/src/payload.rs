//! What an agent sends for one frame: the header (pose, calibration) and the
//! tensors the scenario's `model.share` asks for, laid out so they can be
//! written straight into a loaned shared-memory sample.

use crate::bev_raster::{BevGrid, rasterise};
use nalgebra::Isometry3;
use sim::capture::AgentCapture;
use sim::scenario::PayloadKind;
use wire::{CameraCalib, DType, Header, MAX_CAMERAS, PayloadLayout, Pose, TensorSpec, WireError, modality};

/// One tensor and how to write it.
#[derive(Debug, Clone)]
enum Part {
    /// Points moved to the agent frame: [N, 4] f32 (x, y, z, intensity).
    Points(Vec<[f32; 4]>),
    /// BEV counts and max height of the points: [2, H, W] f32.
    Bev {
        points: Vec<[f32; 4]>,
        sensor_to_agent: Isometry3<f64>,
    },
    /// Bytes the model stage already laid out (features, boxes; see `encoder`).
    Bytes(Vec<u8>),
}

/// A message ready to be written into a payload buffer.
#[derive(Debug, Clone)]
pub struct Outgoing {
    pub layout: PayloadLayout,
    parts: Vec<Part>,
}

impl Outgoing {
    /// Builds the message of `capture` for run `run_id`: the raw payloads
    /// `share` names plus the model stage's tensors `learned`.
    pub fn new(
        capture: &AgentCapture,
        run_id: u64,
        share: &[PayloadKind],
        learned: Vec<(TensorSpec, Vec<u8>)>,
    ) -> Result<Outgoing, WireError> {
        let mut base = Header::new(
            run_id,
            capture.agent as u32,
            capture.frame,
            capture.time_us,
            Pose::from_isometry(&capture.pose),
        );
        let cams = &capture.cameras[..capture.cameras.len().min(MAX_CAMERAS)];
        base.camera_count = cams.len() as u32;
        for (slot, c) in base.cameras.iter_mut().zip(cams) {
            let k = &c.intrinsics;
            *slot = CameraCalib {
                width: k.width,
                height: k.height,
                intrinsics: [k.fx, k.fy, k.cx, k.cy],
                optical_to_agent: Pose::from_isometry(&c.optical_to_agent),
            };
        }
        let mut specs = Vec::new();
        let mut parts = Vec::new();
        let mut flags = 0;
        if let Some(l) = &capture.lidar {
            for kind in share {
                match kind {
                    PayloadKind::RawPoints => {
                        let pts = perception::sample::points_in_agent_frame(l);
                        specs.push(TensorSpec::raw("points", DType::F32, &[pts.len().max(1) as u32, 4]));
                        if pts.is_empty() {
                            // A zero-length dimension is not allowed on the wire: send one zero point.
                            parts.push(Part::Points(vec![[0.0; 4]]));
                        } else {
                            parts.push(Part::Points(pts));
                        }
                        flags |= modality::RAW_POINTS;
                    }
                    PayloadKind::LidarBev => {
                        let g = BevGrid::CPU;
                        specs.push(TensorSpec::raw(
                            "bev",
                            DType::F32,
                            &[2, g.height as u32, g.width as u32],
                        ));
                        parts.push(Part::Bev {
                            points: l.cloud.points.clone(),
                            sensor_to_agent: l.sensor_to_agent,
                        });
                        flags |= modality::LIDAR_BEV;
                    }
                    // Made by the model stage.
                    PayloadKind::Boxes | PayloadKind::BevFeatures | PayloadKind::CameraFeatures => {}
                }
            }
        }
        for (spec, bytes) in learned {
            flags |= match spec.name.as_str() {
                "boxes" => modality::BOXES,
                "camera_features" => modality::CAMERA_FEATURES,
                _ => modality::LIDAR_BEV,
            };
            specs.push(spec);
            parts.push(Part::Bytes(bytes));
        }
        let layout = PayloadLayout::new(base, flags, &specs)?;
        Ok(Outgoing { layout, parts })
    }

    /// Writes every tensor into its range of `payload` (`layout.payload_len()` bytes).
    pub fn write(&self, payload: &mut [u8]) {
        for (part, range) in self.parts.iter().zip(&self.layout.ranges) {
            let dst = &mut payload[range.clone()];
            match part {
                Part::Points(pts) => {
                    for (d, v) in dst.chunks_exact_mut(4).zip(pts.iter().flatten()) {
                        d.copy_from_slice(&v.to_le_bytes());
                    }
                }
                Part::Bev {
                    points,
                    sensor_to_agent,
                } => rasterise(&BevGrid::CPU, points, sensor_to_agent, dst),
                Part::Bytes(b) => dst.copy_from_slice(b),
            }
        }
    }

    /// Header and payload as owned values (for recording and tests;
    /// unsealed: a publisher numbers and authenticates what it sends).
    pub fn to_message(&self) -> wire::Message {
        let mut payload = vec![0u8; self.layout.payload_len()];
        self.write(&mut payload);
        wire::Message {
            header: self.layout.header,
            payload,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    #[test]
    fn message_of_a_capture_validates_and_carries_pose_and_calibration() {
        let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/dair_like.toml");
        let s = sim::scenario::load(&file, &[]).unwrap();
        let cap = sim::Simulator::new(&s).capture_agent(1, 3);
        let out = Outgoing::new(&cap, 77, &[PayloadKind::LidarBev, PayloadKind::RawPoints], vec![]).unwrap();
        let m = out.to_message();
        wire::validate(&m.header, &m.payload, Some(77)).unwrap();
        assert_eq!((m.header.sender, m.header.frame, m.header.camera_count), (1, 3, 1));
        assert_eq!(m.header.cameras[0].width, 320);
        let (bev, bytes) = m.tensor("bev").unwrap();
        assert_eq!(bev.dims(), &[2, 64, 128]);
        let counts: f32 = bytes[..64 * 128 * 4]
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .sum();
        assert!(counts > 1000.0, "BEV holds the points in range: {counts}");
        let (pts, _) = m.tensor("points").unwrap();
        assert_eq!(pts.dims()[0] as usize, cap.lidar.as_ref().unwrap().cloud.len());
        assert_eq!(m.header.pose, Pose::from_isometry(&cap.pose));
    }
}
