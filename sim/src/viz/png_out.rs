//! PNG writing.

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// A PNG could not be written.
#[derive(Debug, thiserror::Error)]
#[error("{path}: cannot write PNG: {message}")]
pub struct PngError {
    pub path: PathBuf,
    pub message: String,
}

fn write(
    path: &Path,
    width: u32,
    height: u32,
    color: png::ColorType,
    depth: png::BitDepth,
    data: &[u8],
) -> Result<(), PngError> {
    let err = |m: String| PngError {
        path: path.to_path_buf(),
        message: m,
    };
    let file = File::create(path).map_err(|e| err(e.to_string()))?;
    let mut enc = png::Encoder::new(BufWriter::new(file), width, height);
    enc.set_color(color);
    enc.set_depth(depth);
    enc.set_compression(png::Compression::Fast);
    let mut w = enc.write_header().map_err(|e| err(e.to_string()))?;
    w.write_image_data(data).map_err(|e| err(e.to_string()))?;
    w.finish().map_err(|e| err(e.to_string()))
}

/// Writes an 8-bit RGB image (3 bytes per pixel, row-major).
pub fn write_rgb_png(path: &Path, width: u32, height: u32, rgb: &[u8]) -> Result<(), PngError> {
    write(path, width, height, png::ColorType::Rgb, png::BitDepth::Eight, rgb)
}

/// Writes a depth image as 16-bit grey in millimetres (0 = sky / no return),
/// saturating at 65.535 m.
pub fn write_depth_png(path: &Path, width: u32, height: u32, depth_m: &[f32]) -> Result<(), PngError> {
    let bytes: Vec<u8> = depth_m
        .iter()
        .flat_map(|d| ((d * 1000.0).round().clamp(0.0, 65535.0) as u16).to_be_bytes())
        .collect();
    write(
        path,
        width,
        height,
        png::ColorType::Grayscale,
        png::BitDepth::Sixteen,
        &bytes,
    )
}
