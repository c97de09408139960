//! `v2x fuzz` as CI runs it: 10^4 structured hostile cases through
//! authentication, the emulator and the fusion server's decoding, in the
//! test profile (overflow checks on), with no panic.

mod common;
use common::{json, stderr, v2x};

#[test]
fn ten_thousand_hostile_cases_without_a_panic() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("fuzz.json");
    let o = v2x(&[
        "fuzz",
        "--cases",
        "10000",
        "--seed",
        "7",
        // About 950 of the cases decode: the detector runs on a few of them.
        "--detect-every",
        "250",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let r = json(&out);
    assert_eq!((r["cases"].as_u64(), r["panics"].as_u64()), (Some(10_000), Some(0)));
    assert_eq!(r["invalid_emulator_outputs"], 0);
    let verdicts = r["verdicts"].as_object().unwrap();
    let count = |kind: &str, verdict: &str| verdicts[kind][verdict].as_u64().unwrap_or(0);
    // Every kind of lie was told, and each part of the path saw cases.
    assert_eq!(verdicts.len(), 13, "{verdicts:?}");
    assert!(count("random bytes", "rejected: malformed") > 0);
    assert!(count("flipped bytes", "rejected: bad mac") > 0);
    assert!(count("wrong sender", "rejected: wrong sender") > 0);
    assert!(count("overflowing shape", "emulator: rejected") > 0);
    assert!(count("truncated stream", "undecodable") > 0);
    assert!(count("true shapes", "decoded") > 0);
    let detected: u64 = verdicts.values().map(|v| v["detected"].as_u64().unwrap_or(0)).sum();
    assert!(detected > 0, "the detector ran on hostile inputs: {verdicts:?}");
}
