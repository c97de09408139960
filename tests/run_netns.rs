//! `v2x run` across two hosts: the agents run in their own network namespace
//! (their own network stack, reachable only over a veth link) and reach the
//! channel emulator over zenoh TCP, as agents on another machine would.
//!
//! Needs root and iproute2 (`ip netns`), as this project's CI has; set
//! `V2X_SKIP_NETNS=1` to skip it on a machine without them.

mod common;
use common::{json, stderr};
use serde_json::Value;
use std::process::{Command, Output};

/// Two network namespaces joined by a veth pair, removed on drop.
struct Hosts {
    a: String,
    b: String,
    veth_b: String,
    addr_a: String,
}

fn ip(args: &[&str]) -> Output {
    let o = Command::new("ip").args(args).output().expect("iproute2's ip runs");
    assert!(
        o.status.success(),
        "ip {}: {}",
        args.join(" "),
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

impl Hosts {
    fn new() -> Hosts {
        let id = std::process::id();
        let (a, b) = (format!("v2x{id}a"), format!("v2x{id}b"));
        let (veth_a, veth_b) = (format!("v2x{}a", id % 100_000), format!("v2x{}b", id % 100_000));
        let net = format!("10.213.{}", id % 250);
        let hosts = Hosts {
            a: a.clone(),
            b: b.clone(),
            veth_b: veth_b.clone(),
            addr_a: format!("{net}.1"),
        };
        ip(&["netns", "add", &a]);
        ip(&["netns", "add", &b]);
        ip(&["link", "add", &veth_a, "type", "veth", "peer", "name", &veth_b]);
        ip(&["link", "set", &veth_a, "netns", &a]);
        ip(&["link", "set", &veth_b, "netns", &b]);
        ip(&["-n", &a, "addr", "add", &format!("{net}.1/30"), "dev", &veth_a]);
        ip(&["-n", &b, "addr", "add", &format!("{net}.2/30"), "dev", &veth_b]);
        for (ns, dev) in [(&a, &veth_a), (&b, &veth_b)] {
            ip(&["-n", ns, "link", "set", "lo", "up"]);
            ip(&["-n", ns, "link", "set", dev, "up"]);
        }
        hosts
    }

    /// Bytes host b has sent over its veth link.
    fn tx_bytes_of_b(&self) -> u64 {
        let o = ip(&["-n", &self.b, "-j", "-s", "link", "show", &self.veth_b]);
        let v: Value = serde_json::from_slice(&o.stdout).unwrap();
        v[0]["stats64"]["tx"]["bytes"].as_u64().unwrap()
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        // Deleting a namespace deletes the veth end inside it, and so the pair.
        for ns in [&self.a, &self.b] {
            let _ = Command::new("ip").args(["netns", "delete", ns]).output();
        }
    }
}

fn run_report(o: &Output, out: &std::path::Path) -> Value {
    assert!(o.status.success(), "{}", stderr(o));
    let mut r = json(&out.join("report.json"));
    r["transport"] = Value::Null;
    r
}

#[test]
fn agents_on_another_host_reach_the_channel_over_the_network() {
    if std::env::var_os("V2X_SKIP_NETNS").is_some() {
        eprintln!("V2X_SKIP_NETNS set: skipped");
        return;
    }
    let hosts = Hosts::new();
    let tmp = tempfile::tempdir().unwrap();
    let v2x = env!("CARGO_BIN_EXE_v2x");
    let frames = "world.frames=6";
    let remote = tmp.path().join("remote");
    let launcher = format!("ip netns exec {}", hosts.b);
    let listen = format!("tcp/{}:7447", hosts.addr_a);
    let o = Command::new("ip")
        .args(["netns", "exec", &hosts.a, v2x, "run", common::DAIR])
        .args(common::HARNESS_ONLY)
        .args([
            "--transport",
            "zenoh",
            "--listen",
            &listen,
            "--agent-launcher",
            &launcher,
        ])
        .args(["--set", frames, "--out", remote.to_str().unwrap()])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .unwrap();
    let remote_report = run_report(&o, &remote);
    assert_eq!(remote_report["ledger"]["total"], 12, "{}", remote_report["ledger"]);
    assert_eq!(remote_report["ledger"]["delivered"], 12, "{}", remote_report["ledger"]);
    // Every agent's payload (at least its 64 KiB BEV raster per frame) left host b over the link.
    let sent = hosts.tx_bytes_of_b();
    assert!(sent >= 2 * 6 * 65_536, "host b sent {sent} bytes");
    // The same run with every process on one host gives the same report.
    let local = tmp.path().join("local");
    let o = Command::new(v2x)
        .args(["run", common::DAIR])
        .args(common::HARNESS_ONLY)
        .args(["--transport", "zenoh"])
        .args(["--set", frames, "--out", local.to_str().unwrap()])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .unwrap();
    assert_eq!(run_report(&o, &local), remote_report);
    // A launcher only makes sense with a network transport.
    let o = Command::new(v2x)
        .args(["run", common::DAIR])
        .args(common::HARNESS_ONLY)
        .args(["--agent-launcher", &launcher])
        .args(["--out", tmp.path().join("bad").to_str().unwrap()])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("--agent-launcher") && stderr(&o).contains("--transport zenoh"),
        "{}",
        stderr(&o)
    );
}
