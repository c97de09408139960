//! `--frames A..B` ranges (B excluded, as in Rust), checked against the
//! scenario's frame count.

use std::ops::Range;

/// Parses `A..B` (or a single frame `A`) and checks it lies in `0..frames`.
pub fn parse_frames(text: &str, frames: u64) -> Result<Range<u64>, String> {
    let bad = || format!("--frames {text}: expected A..B (B excluded) or a single frame number");
    let range = match text.split_once("..") {
        Some((a, b)) => {
            let a: u64 = a.trim().parse().map_err(|_| bad())?;
            let b: u64 = b.trim().parse().map_err(|_| bad())?;
            a..b
        }
        None => {
            let a: u64 = text.trim().parse().map_err(|_| bad())?;
            a..a + 1
        }
    };
    if range.is_empty() {
        return Err(format!("--frames {text}: empty range"));
    }
    if range.end > frames {
        return Err(format!(
            "--frames {text}: beyond the scenario's world.frames = {frames} (frames are 0..{frames})"
        ));
    }
    Ok(range)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges() {
        assert_eq!(parse_frames("0..5", 100), Ok(0..5));
        assert_eq!(parse_frames("7", 100), Ok(7..8));
        assert!(parse_frames("5..5", 100).unwrap_err().contains("empty"));
        assert!(parse_frames("0..101", 100).unwrap_err().contains("world.frames = 100"));
        assert!(parse_frames("a..3", 100).unwrap_err().contains("expected A..B"));
    }
}
