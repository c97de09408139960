//! `--frames A..B` ranges (B excluded, as in Rust), checked against the
//! scenario's frame count, and `--seeds` lists of world seeds.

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

/// The worlds of a `--seeds` flag (one value to clap, a list to us).
#[derive(Debug, Clone, PartialEq)]
pub struct Seeds(pub Vec<u64>);

impl std::str::FromStr for Seeds {
    type Err = String;

    fn from_str(text: &str) -> Result<Seeds, String> {
        parse_seeds(text).map(Seeds)
    }
}

/// Most worlds one `--seeds` may name.
pub const MAX_SEEDS: usize = 1000;

/// Parses world seeds: `A..B` (B excluded) or `S1,S2,...`, each once;
/// returned in ascending order.
pub fn parse_seeds(text: &str) -> Result<Vec<u64>, String> {
    let bad = || format!("--seeds {text}: expected A..B (B excluded) or S1,S2,... (world seeds)");
    let seeds: Vec<u64> = match text.split_once("..") {
        Some((a, b)) => {
            let a: u64 = a.trim().parse().map_err(|_| bad())?;
            let b: u64 = b.trim().parse().map_err(|_| bad())?;
            if b.saturating_sub(a) > MAX_SEEDS as u64 {
                return Err(format!("--seeds {text}: more than {MAX_SEEDS} worlds"));
            }
            (a..b).collect()
        }
        None => text
            .split(',')
            .map(|s| s.trim().parse().map_err(|_| bad()))
            .collect::<Result<_, _>>()?,
    };
    if seeds.is_empty() {
        return Err(format!("--seeds {text}: no world"));
    }
    if seeds.len() > MAX_SEEDS {
        return Err(format!("--seeds {text}: more than {MAX_SEEDS} worlds"));
    }
    if let Some(s) = seeds.iter().enumerate().find(|(i, s)| seeds[..*i].contains(s)) {
        return Err(format!("--seeds {text}: world {} twice", s.1));
    }
    // In order, so runs, pooled frames and reports list worlds alike.
    let mut seeds = seeds;
    seeds.sort_unstable();
    Ok(seeds)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seed_lists() {
        assert_eq!(parse_seeds("7001..7004"), Ok(vec![7001, 7002, 7003]));
        assert_eq!(parse_seeds("7001, 9"), Ok(vec![9, 7001]));
        assert!(parse_seeds("5..5").unwrap_err().contains("no world"));
        assert!(parse_seeds("1,x").unwrap_err().contains("expected A..B"));
        assert!(parse_seeds("3,3").unwrap_err().contains("world 3 twice"));
        assert!(parse_seeds("0..100000").unwrap_err().contains("more than 1000"));
    }

    #[test]
    fn ranges() {
        assert_eq!(parse_frames("0..5", 100), Ok(0..5));
        assert_eq!(parse_frames("7", 100), Ok(7..8));
        assert!(parse_frames("5..5", 100).unwrap_err().contains("empty"));
        assert!(parse_frames("0..101", 100).unwrap_err().contains("world.frames = 100"));
        assert!(parse_frames("a..3", 100).unwrap_err().contains("expected A..B"));
    }
}
