//! What one sender's message holds once decoded at the receiver: every
//! tensor the fusion server can use, back through the link's codecs exactly
//! as a receiver would, and the pose and camera calibration the header
//! carries (noise included).

use perception::boxes::{Box3, Detection};
use wire::codec::decode_within;
use wire::{CameraCalib, CodecId, DType, Message};

/// A decoded f32 tensor.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureMap {
    pub dims: Vec<usize>,
    pub values: Vec<f32>,
    /// The values are the learned autoencoder's latent; the receiver's model decodes them.
    pub autoencoded: bool,
    /// Sent sparse (`bev_features` only): the flat level-0 cells the values
    /// ([C, k], `dims`) belong to (`wire::sparse`); the receiver scatters
    /// them into its model's grid.
    pub cells: Option<Vec<u32>>,
}

/// What one sender delivered for a frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Received {
    pub sender: usize,
    /// The header's pose (agent -> world, as transmitted).
    pub pose: wire::Pose,
    /// Agent-frame points [x, y, z, intensity] (`raw_points`).
    pub points: Option<Vec<[f32; 4]>>,
    /// The level-0 BEV map [C, H, W] of a learned arch (`bev_features`).
    pub bev_features: Option<FeatureMap>,
    /// F_cam of every camera [K, C2, H2, W2] (`camera_features`), in header camera order.
    pub camera_features: Option<FeatureMap>,
    /// The sender's camera calibration (header).
    pub cameras: Vec<CameraCalib>,
    /// The sender's own boxes, its frame (`boxes`).
    pub boxes: Option<Vec<Detection>>,
    /// How much older than the frame being fused the message is,
    /// microseconds (0: the frame's own; more: it stands in as stale data).
    pub staleness_us: u64,
}

/// A message the receiver cannot use, naming the tensor.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("sender {sender} frame {frame}, tensor `{tensor}`: {message}")]
pub struct DecodeError {
    pub sender: u32,
    pub frame: u64,
    pub tensor: String,
    pub message: String,
}

/// Decodes every tensor of a validated message the fusion server knows;
/// a tensor whose shape implies more than `max_tensor_bytes` is refused
/// before anything is inflated.
pub fn decode(m: &Message, max_tensor_bytes: u64) -> Result<Received, DecodeError> {
    let fail = |tensor: &str, message: String| DecodeError {
        sender: m.header.sender,
        frame: m.header.frame,
        tensor: tensor.to_string(),
        message,
    };
    let f32s = |name: &str| -> Result<Option<FeatureMap>, DecodeError> {
        let Some((desc, bytes)) = m.tensor(name) else {
            return Ok(None);
        };
        let mut stages: Vec<CodecId> = desc.codec_stages();
        let autoencoded = stages.first() == Some(&CodecId::Autoencoder);
        if autoencoded {
            // The shape is the latent's; the lossless stages after it decode here.
            stages.remove(0);
        }
        if DType::from_u8(desc.dtype) != Some(DType::F32) {
            return Err(fail(name, "expected f32".into()));
        }
        let raw = decode_within(bytes, &stages, DType::F32, desc.dims(), max_tensor_bytes)
            .map_err(|e| fail(name, e.to_string()))?;
        Ok(Some(FeatureMap {
            dims: desc.dims().iter().map(|&d| d as usize).collect(),
            values: raw
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
                .collect(),
            autoencoded,
            cells: None,
        }))
    };
    let plain = |name: &str, t: Option<FeatureMap>, width: usize| -> Result<Option<FeatureMap>, DecodeError> {
        match t {
            Some(t) if t.autoencoded => Err(fail(name, "only bev_features may be autoencoded".into())),
            Some(t) if t.dims.len() != 2 || t.dims[1] != width => {
                Err(fail(name, format!("shape {:?}, expected [N, {width}]", t.dims)))
            }
            t => Ok(t),
        }
    };
    let points = plain("points", f32s("points")?, 4)?
        .map(|t| t.values.chunks_exact(4).map(|c| [c[0], c[1], c[2], c[3]]).collect());
    let boxes = plain("boxes", f32s("boxes")?, 8)?.map(|t| {
        t.values
            .chunks_exact(8)
            // A zero-score row stands for "no boxes" (no zero-length tensors on the wire).
            .filter(|c| c[7] > 0.0)
            .map(|c| Detection {
                bbox: Box3 {
                    x: c[0] as f64,
                    y: c[1] as f64,
                    z: c[2] as f64,
                    l: c[3] as f64,
                    w: c[4] as f64,
                    h: c[5] as f64,
                    yaw: c[6] as f64,
                },
                score: c[7] as f64,
            })
            .collect()
    });
    let mut bev_features = f32s("bev_features")?;
    let cells = match m.tensor("bev_cells") {
        None => None,
        Some((desc, bytes)) => {
            let stages: Vec<CodecId> = desc.codec_stages();
            if DType::from_u8(desc.dtype) != Some(DType::U32) || desc.dims().len() != 1 {
                return Err(fail("bev_cells", "expected u32 [k]".into()));
            }
            let raw = decode_within(bytes, &stages, DType::U32, desc.dims(), max_tensor_bytes)
                .map_err(|e| fail("bev_cells", e.to_string()))?;
            Some(
                raw.chunks_exact(4)
                    .map(|c| u32::from_le_bytes(c.try_into().expect("4 bytes")))
                    .collect::<Vec<u32>>(),
            )
        }
    };
    match (&mut bev_features, cells) {
        (Some(t), None) if t.dims.len() != 3 => {
            return Err(fail("bev_features", format!("shape {:?}, expected [C, H, W]", t.dims)));
        }
        (Some(t), Some(cells)) => {
            if t.autoencoded || t.dims.len() != 2 || t.dims[1] != cells.len() {
                return Err(fail(
                    "bev_features",
                    format!(
                        "shape {:?}, expected [C, {}] for the sparse map's cells",
                        t.dims,
                        cells.len()
                    ),
                ));
            }
            t.cells = Some(cells);
        }
        (None, Some(_)) => return Err(fail("bev_cells", "cells without bev_features".into())),
        _ => {}
    }
    let camera_features = f32s("camera_features")?;
    let n_cams = m.header.camera_count.min(wire::MAX_CAMERAS as u32) as usize;
    if let Some(t) = &camera_features
        && (t.autoencoded || t.dims.len() != 4 || t.dims[0] != n_cams)
    {
        return Err(fail(
            "camera_features",
            format!("shape {:?}, expected [{n_cams} cameras, C2, H2, W2]", t.dims),
        ));
    }
    Ok(Received {
        sender: m.header.sender as usize,
        pose: m.header.pose,
        points,
        bev_features,
        camera_features,
        cameras: m.header.cameras[..n_cams].to_vec(),
        boxes,
        staleness_us: 0,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use wire::{Header, TensorSpec};

    fn message(parts: Vec<(TensorSpec, Vec<u8>)>, cameras: u32) -> Message {
        let mut h = Header::new(9, 1, 4, 400_000, [1.0, 2.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        h.camera_count = cameras;
        let specs: Vec<(TensorSpec, &[u8])> = parts.iter().map(|(s, b)| (s.clone(), b.as_slice())).collect();
        Message::build(h, 0, &specs).unwrap()
    }

    fn f32_bytes(v: &[f32]) -> Vec<u8> {
        v.iter().flat_map(|x| x.to_le_bytes()).collect()
    }

    #[test]
    fn every_tensor_decodes_through_its_codecs_and_bad_shapes_are_named() {
        let latent: Vec<f32> = (0..2 * 3 * 4).map(|i| i as f32 * 0.5).collect();
        let lz4 = wire::codec::Chain {
            stages: vec![CodecId::Lz4],
            zlib_level: 6,
        }
        .encode(&f32_bytes(&latent), DType::F32, &[2, 3, 4])
        .unwrap();
        let boxes = [
            1.0, 2.0, 0.5, 4.0, 2.0, 1.5, 0.3, 0.9, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
        ];
        let m = message(
            vec![
                (
                    TensorSpec {
                        name: "bev_features".into(),
                        dtype: DType::F32,
                        shape: vec![2, 3, 4],
                        codecs: vec![CodecId::Autoencoder, CodecId::Lz4],
                        len: lz4.len() as u64,
                        partial: false,
                    },
                    lz4,
                ),
                (TensorSpec::raw("boxes", DType::F32, &[2, 8]), f32_bytes(&boxes)),
                (
                    TensorSpec::raw("camera_features", DType::F32, &[1, 2, 1, 1]),
                    f32_bytes(&[3.0, 4.0]),
                ),
            ],
            1,
        );
        let r = decode(&m, 1 << 20).unwrap();
        let bev = r.bev_features.unwrap();
        assert!(bev.autoencoded);
        assert_eq!((bev.dims, bev.values), (vec![2, 3, 4], latent));
        let b = r.boxes.unwrap();
        assert_eq!(b.len(), 1, "the zero-score row means no box");
        assert!((b[0].bbox.yaw - 0.3).abs() < 1e-6 && (b[0].score - 0.9).abs() < 1e-6);
        assert_eq!(r.camera_features.unwrap().values, vec![3.0, 4.0]);
        assert_eq!((r.cameras.len(), r.sender, r.points), (1, 1, None));
        // Camera features for more cameras than the header calibrates: refused by name.
        let bad = message(
            vec![(
                TensorSpec::raw("camera_features", DType::F32, &[2, 1, 1, 1]),
                f32_bytes(&[1.0, 2.0]),
            )],
            1,
        );
        let e = decode(&bad, 1 << 20).unwrap_err().to_string();
        assert!(e.contains("camera_features") && e.contains("sender 1 frame 4"), "{e}");
        let bad = message(
            vec![(TensorSpec::raw("points", DType::F32, &[2, 3]), f32_bytes(&[0.0; 6]))],
            0,
        );
        assert!(decode(&bad, 1 << 20).unwrap_err().to_string().contains("points"));
    }

    #[test]
    fn a_sparse_map_carries_its_cells_and_lies_about_them_are_named() {
        let cells: Vec<u8> = [3u32, 9, 17].iter().flat_map(|c| c.to_le_bytes()).collect();
        let values = f32_bytes(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        let sparse = |cells_shape: &[u32], values_shape: &[u32]| {
            message(
                vec![
                    (TensorSpec::raw("bev_cells", DType::U32, cells_shape), cells.clone()),
                    (
                        TensorSpec::raw("bev_features", DType::F32, values_shape),
                        values.clone(),
                    ),
                ],
                0,
            )
        };
        let bev = decode(&sparse(&[3], &[2, 3]), 1 << 20).unwrap().bev_features.unwrap();
        assert_eq!(
            (bev.dims, bev.cells, bev.values),
            (vec![2, 3], Some(vec![3, 9, 17]), vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
        );
        // Values for 2 cells but 3 indices, or a dense shape beside indices: refused.
        let e = decode(&sparse(&[3], &[3, 2]), 1 << 20).unwrap_err().to_string();
        assert!(e.contains("bev_features") && e.contains("[C, 3]"), "{e}");
        let e = decode(&sparse(&[3], &[1, 2, 3]), 1 << 20).unwrap_err().to_string();
        assert!(e.contains("[C, 3]"), "{e}");
        let e = decode(&sparse(&[1, 3], &[2, 3]), 1 << 20).unwrap_err().to_string();
        assert!(e.contains("bev_cells") && e.contains("u32 [k]"), "{e}");
        let alone = message(vec![(TensorSpec::raw("bev_cells", DType::U32, &[3]), cells.clone())], 0);
        assert!(
            decode(&alone, 1 << 20)
                .unwrap_err()
                .to_string()
                .contains("cells without bev_features")
        );
    }
}
