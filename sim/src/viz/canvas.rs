//! A minimal RGB raster with lines and filled convex polygons.

/// An RGB image being drawn on.
#[derive(Debug, Clone)]
pub struct Canvas {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
}

impl Canvas {
    /// A canvas filled with `bg`.
    pub fn new(width: u32, height: u32, bg: [u8; 3]) -> Canvas {
        Canvas {
            width,
            height,
            rgb: bg.iter().copied().cycle().take((width * height * 3) as usize).collect(),
        }
    }

    /// Sets a pixel; coordinates outside the canvas are ignored.
    pub fn put(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as u32) < self.width && (y as u32) < self.height {
            let i = (y as usize * self.width as usize + x as usize) * 3;
            self.rgb[i..i + 3].copy_from_slice(&c);
        }
    }

    /// A line between two points (DDA, one pixel wide).
    pub fn line(&mut self, a: [f64; 2], b: [f64; 2], c: [u8; 3]) {
        let n = (b[0] - a[0]).abs().max((b[1] - a[1]).abs()).ceil().clamp(1.0, 1e5) as usize;
        for i in 0..=n {
            let t = i as f64 / n as f64;
            self.put(
                (a[0] + (b[0] - a[0]) * t).round() as i64,
                (a[1] + (b[1] - a[1]) * t).round() as i64,
                c,
            );
        }
    }

    /// Closed polygon outline.
    pub fn polygon(&mut self, pts: &[[f64; 2]], c: [u8; 3]) {
        for i in 0..pts.len() {
            self.line(pts[i], pts[(i + 1) % pts.len()], c);
        }
    }

    /// Filled convex (or any simple) polygon by scanlines through pixel centres.
    pub fn fill_polygon(&mut self, pts: &[[f64; 2]], c: [u8; 3]) {
        let y0 = pts.iter().map(|p| p[1]).fold(f64::INFINITY, f64::min).floor().max(0.0) as i64;
        let y1 = pts
            .iter()
            .map(|p| p[1])
            .fold(f64::NEG_INFINITY, f64::max)
            .ceil()
            .min(self.height as f64) as i64;
        let mut xs = Vec::new();
        for y in y0..y1 {
            let yc = y as f64 + 0.5;
            xs.clear();
            for i in 0..pts.len() {
                let (p, q) = (pts[i], pts[(i + 1) % pts.len()]);
                if (p[1] <= yc) != (q[1] <= yc) {
                    xs.push(p[0] + (yc - p[1]) / (q[1] - p[1]) * (q[0] - p[0]));
                }
            }
            xs.sort_by(|a, b| a.total_cmp(b));
            for pair in xs.chunks(2) {
                if let [a, b] = pair {
                    for x in (a - 0.5).ceil() as i64..=(b - 0.5).floor() as i64 {
                        self.put(x, y, c);
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fill_covers_exactly_the_pixel_centres_inside() {
        let mut c = Canvas::new(10, 10, [0, 0, 0]);
        c.fill_polygon(&[[2.0, 2.0], [6.0, 2.0], [6.0, 5.0], [2.0, 5.0]], [255, 0, 0]);
        let lit = c.rgb.chunks(3).filter(|p| p[0] == 255).count();
        assert_eq!(lit, 4 * 3);
        c.line([0.0, 9.0], [9.0, 9.0], [0, 255, 0]);
        assert_eq!(c.rgb.chunks(3).filter(|p| p[1] == 255).count(), 10);
    }
}
