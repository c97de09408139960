//! Pictures for people: a small raster canvas, PNG output and the bird's-eye
//! view of a frame.

mod bev;
mod canvas;
mod png_out;

pub use bev::{BevView, draw_bev};
pub use canvas::Canvas;
pub use png_out::{PngError, write_depth_png, write_rgb_png};
