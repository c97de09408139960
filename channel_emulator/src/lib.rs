//! The channel emulator: a sans-IO link model (messages and time in, fates and
//! arrival times out) with codecs, pose noise, bandwidth and queueing, latency,
//! loss and deadlines, plus the `v2x-channel` process shell. Filled by the
//! communication issue.
