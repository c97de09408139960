//! `v2x run --observer DIR`: credentials with which an outside tool (for
//! example a Python eclipse-zenoh client) watches a zenoh TLS run: the
//! run's authority, a certificate whose common name is the observer's (the
//! run's sessions let it subscribe, not publish: `zenoh_peer::observer_acl`),
//! its key, and a zenoh configuration that uses them. The directory is
//! readable by its owner only.

use anyhow::{Context, Result};
use std::os::unix::fs::{DirBuilderExt, OpenOptionsExt, PermissionsExt};
use std::path::Path;
use transport::tls::{OBSERVER_NAME, RunCa};

fn write_private(path: &Path, text: &str) -> Result<()> {
    use std::io::Write;
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .mode(0o600)
        .open(path)
        .with_context(|| format!("{}: cannot write", path.display()))?;
    // `mode` only applies to a new file: an existing one is made private too, before the write.
    f.set_permissions(std::fs::Permissions::from_mode(0o600))
        .with_context(|| format!("{}: cannot make private", path.display()))?;
    f.write_all(text.as_bytes())
        .with_context(|| format!("{}: cannot write", path.display()))
}

/// Writes `ca.pem`, `observer.pem`, `observer.key` and `zenoh.json5`
/// (connecting to `peers`, the run's listening endpoints) into `dir`.
pub fn write(dir: &Path, ca: &RunCa, run_id: u64, peers: &[String]) -> Result<()> {
    std::fs::DirBuilder::new()
        .recursive(true)
        .mode(0o700)
        .create(dir)
        .with_context(|| format!("{}: cannot create", dir.display()))?;
    std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o700))
        .with_context(|| format!("{}: cannot make private", dir.display()))?;
    let creds = ca.issue(OBSERVER_NAME)?;
    let (ca_pem, cert, key) = (dir.join("ca.pem"), dir.join("observer.pem"), dir.join("observer.key"));
    write_private(&ca_pem, &creds.ca_pem)?;
    write_private(&cert, &creds.cert_pem)?;
    write_private(&key, &creds.key_pem)?;
    let endpoints: Vec<String> = peers.iter().map(|e| e.replacen("tcp/", "tls/", 1)).collect();
    let config = serde_json::json!({
        "mode": "peer",
        "connect": { "endpoints": endpoints },
        "scouting": { "multicast": { "enabled": false }, "gossip": { "enabled": false } },
        "transport": { "link": { "tls": {
            "root_ca_certificate": ca_pem,
            "connect_certificate": cert,
            "connect_private_key": key,
            "enable_mtls": true,
            "verify_name_on_connect": false,
        } } },
    });
    let text = format!(
        "// A zenoh configuration for watching run {run_id:016x} read-only: subscribe to v2x/{run_id:016x}/**\n{}\n",
        serde_json::to_string_pretty(&config)?
    );
    write_private(&dir.join("zenoh.json5"), &text)
}
