//! A run no other process can spoof or read: a rogue peer (this test,
//! with the zenoh crate and no key of the run) finds a zenoh run's
//! endpoints on the children's command lines, as any local user could.
//! Over TLS (the default) it cannot connect without the run's credentials,
//! and with an observer's it can read but not publish. Without TLS
//! (`--insecure-zenoh`) it gets in and sends forged, replayed and
//! mis-addressed messages: every one is rejected and counted. Either way
//! the run's results equal an undisturbed run's.

mod common;
use common::{HARNESS_ONLY, json, stderr_and_logs};
use serde_json::Value;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};
use wire::auth::{RunSecret, Sealer, Stream};
use wire::{DType, Header, Message, TensorSpec};
use zenoh::Wait;

/// The arguments of the running `bin` child whose `--scenario` lies in `out`.
fn child_args(out: &Path, bin: &str) -> Option<Vec<String>> {
    let scenario = out.join("scenario.toml").display().to_string();
    for entry in std::fs::read_dir("/proc").ok()?.flatten() {
        let Ok(raw) = std::fs::read(entry.path().join("cmdline")) else {
            continue;
        };
        let argv: Vec<String> = raw
            .split(|&b| b == 0)
            .filter(|a| !a.is_empty())
            .map(|a| String::from_utf8_lossy(a).into_owned())
            .collect();
        if argv.first().is_some_and(|a| a.ends_with(bin))
            && argv.windows(2).any(|w| w[0] == "--scenario" && w[1] == scenario)
        {
            return Some(argv);
        }
    }
    None
}

fn flag(argv: &[String], name: &str) -> Vec<String> {
    argv.windows(2).filter(|w| w[0] == name).map(|w| w[1].clone()).collect()
}

/// What the rogue sent.
#[derive(Default, Debug)]
struct Sent {
    forged: u64,
    replayed: u64,
    misaddressed: u64,
}

/// What the rogue saw and sent.
#[derive(Default, Debug)]
struct Attack {
    sent: Sent,
    /// Genuine link messages it received.
    heard: u64,
}

/// Joins the run through the channel's endpoints (with `config`'s
/// credentials, if any) and attacks until the run ends.
fn attack(out: &Path, run: &mut std::process::Child, mut config: zenoh::Config) -> Attack {
    let deadline = Instant::now() + Duration::from_secs(60);
    let argv = loop {
        if let Some(a) = child_args(out, "v2x-channel") {
            break a;
        }
        assert!(
            run.try_wait().unwrap().is_none(),
            "the run ended before the rogue found it"
        );
        assert!(Instant::now() < deadline, "no v2x-channel child appeared");
        std::thread::sleep(Duration::from_millis(20));
    };
    let run_id = u64::from_str_radix(&flag(&argv, "--run-id")[0], 16).unwrap();
    // The channel listens for agents and connects to the fusion server.
    let mut endpoints = flag(&argv, "--listen");
    endpoints.extend(flag(&argv, "--connect"));
    let tls: Vec<String> = endpoints.iter().map(|e| e.replacen("tcp/", "tls/", 1)).collect();
    if config
        .get_json("transport/link/tls/root_ca_certificate")
        .is_ok_and(|v| v != "null")
    {
        endpoints = tls;
    } else {
        // Without credentials: both plain TCP and TLS without a certificate.
        endpoints.extend(tls);
    }
    config.insert_json5("mode", r#""peer""#).unwrap();
    config
        .insert_json5("connect/endpoints", &serde_json::to_string(&endpoints).unwrap())
        .unwrap();
    config.insert_json5("scouting/multicast/enabled", "false").unwrap();
    let session = zenoh::open(config).wait().unwrap();
    let topic = |t: &str| format!("v2x/{run_id:016x}/{t}");
    // Eavesdropping works without TLS: the channel sends its link messages to every subscriber.
    let link_sub = session.declare_subscriber(topic("link")).wait().unwrap();
    let wrong_key = RunSecret::from_bytes([0xEE; 32]).stream_key(run_id, Stream::Agent(1));
    let mut forger = Sealer::new(wrong_key);
    let mut sent = Sent::default();
    let mut heard = 0;
    let mut frame = 0u64;
    while run.try_wait().unwrap().is_none() {
        // A plausible agent-1 message under a key that is not the run's.
        let values = vec![0u8; 2 * 64 * 128 * 4];
        let mut m = Message::build(
            Header::new(run_id, 1, frame, frame * 100_000, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]),
            wire::modality::LIDAR_BEV,
            &[(TensorSpec::raw("bev", DType::F32, &[2, 64, 128]), &values)],
        )
        .unwrap();
        forger.seal(&mut m.header, &m.payload);
        let _ = session.put(topic("agent/1"), m.encode()).wait();
        sent.forged += 1;
        frame += 1;
        // Paced, so the flood stays below the receivers' rejection limit (auth::MAX_REJECTED).
        std::thread::sleep(Duration::from_millis(10));
        if let Ok(Some(sample)) = link_sub.try_recv() {
            heard += 1;
            let genuine = sample.payload().to_bytes().to_vec();
            // The same bytes again on their own topic, and on an agent's.
            if session.put(topic("link"), genuine.clone()).wait().is_ok() {
                sent.replayed += 1;
            }
            if session.put(topic("agent/0"), genuine).wait().is_ok() {
                sent.misaddressed += 1;
            }
        }
    }
    Attack { sent, heard }
}

fn without_security(mut report: Value) -> Value {
    report.as_object_mut().unwrap().remove("security");
    report
}

/// The run's arguments (harness only, zenoh, 40 frames) into `out`, then `extra`.
fn args(out: &Path, extra: &[&str]) -> Vec<String> {
    let mut a: Vec<String> = ["run", common::DAIR].iter().map(|s| s.to_string()).collect();
    a.extend(HARNESS_ONLY.iter().map(|s| s.to_string()));
    a.extend(
        ["--transport", "zenoh", "--set", "world.frames=40", "--out"]
            .iter()
            .map(|s| s.to_string()),
    );
    a.push(out.display().to_string());
    a.extend(extra.iter().map(|s| s.to_string()));
    a
}

/// An undisturbed run's report, then a run under attack by a rogue with
/// `config` (given the run's output directory): (quiet, attacked, attack).
fn quiet_and_attacked(
    tmp: &Path,
    extra: &[&str],
    config: impl Fn(&Path) -> zenoh::Config,
) -> (std::path::PathBuf, std::path::PathBuf, Attack) {
    let quiet = tmp.join("quiet");
    let o = Command::new(env!("CARGO_BIN_EXE_v2x"))
        .args(args(&quiet, extra))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr_and_logs(&o, &quiet));
    let attacked = tmp.join("attacked");
    let mut run = Command::new(env!("CARGO_BIN_EXE_v2x"))
        .args(args(&attacked, extra))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let attack = attack(&attacked, &mut run, config(tmp));
    let o = run.wait_with_output().unwrap();
    assert!(
        o.status.success(),
        "the run completes under attack: {}",
        stderr_and_logs(&o, &attacked)
    );
    (quiet, attacked, attack)
}

/// Results equal the quiet run's, apart from the security counts.
fn assert_unchanged(quiet: &Path, attacked: &Path) {
    assert_eq!(
        without_security(json(&attacked.join("report.json"))),
        without_security(json(&quiet.join("report.json")))
    );
    for file in ["frames.json", "outcomes.json"] {
        assert_eq!(json(&attacked.join(file)), json(&quiet.join(file)), "{file}");
    }
}

#[test]
fn without_the_runs_credentials_a_peer_cannot_connect_to_a_tls_run() {
    let tmp = tempfile::tempdir().unwrap();
    let (quiet, attacked, attack) = quiet_and_attacked(tmp.path(), &[], |_| zenoh::Config::default());
    assert!(attack.sent.forged >= 10, "{attack:?}");
    assert_eq!(attack.heard, 0, "nothing to read without the run's certificate");
    assert_eq!(
        json(&attacked.join("report.json"))["security"]["rejected"]["total"],
        0,
        "nothing got in"
    );
    assert_unchanged(&quiet, &attacked);
}

#[test]
fn an_observer_reads_a_tls_run_but_cannot_publish_into_it() {
    let tmp = tempfile::tempdir().unwrap();
    let observer = tmp.path().join("observer");
    let obs = observer.to_str().unwrap().to_string();
    let (quiet, attacked, attack) = quiet_and_attacked(tmp.path(), &["--observer", &obs], |_| {
        // The run writes the credentials before its processes start.
        let file = observer.join("zenoh.json5");
        let deadline = Instant::now() + Duration::from_secs(30);
        while !file.exists() && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(10));
        }
        let mut c = zenoh::Config::from_file(&file).unwrap();
        // The endpoints come from the run's command lines (this run's, not the quiet one's).
        c.insert_json5("connect/endpoints", "[]").unwrap();
        c
    });
    assert!(attack.heard >= 5, "the observer reads the link: {attack:?}");
    assert!(attack.sent.forged >= 10 && attack.sent.replayed >= 5, "{attack:?}");
    // zenoh's access control drops the observer's publications before they reach anyone.
    assert_eq!(json(&attacked.join("report.json"))["security"]["rejected"]["total"], 0);
    assert_unchanged(&quiet, &attacked);
    let mode = std::fs::metadata(observer.join("observer.key")).unwrap().permissions();
    assert_eq!(
        std::os::unix::fs::PermissionsExt::mode(&mode) & 0o077,
        0,
        "the key is its owner's only"
    );
}

#[test]
fn over_insecure_zenoh_forged_replayed_and_misaddressed_messages_are_rejected_and_counted() {
    let tmp = tempfile::tempdir().unwrap();
    let (quiet, attacked, attack) = quiet_and_attacked(tmp.path(), &["--insecure-zenoh"], |_| zenoh::Config::default());
    let sent = &attack.sent;
    assert!(
        sent.forged >= 10 && sent.replayed >= 5,
        "the rogue got to send: {attack:?}"
    );
    let report = json(&attacked.join("report.json"));
    let security = &report["security"]["rejected"];
    let by = &security["by_stream"];
    assert!(
        by["agent/1"]["bad mac"].as_u64().unwrap() >= 5,
        "forgeries counted: {security}"
    );
    assert!(
        by["link"]["replay"].as_u64().unwrap() >= 3,
        "replays counted: {security}"
    );
    assert!(
        by["agent/0"]["bad mac"].as_u64().unwrap() >= 3,
        "mis-addressed counted: {security}"
    );
    // At most what was sent (the last few may land after the receivers stopped reading).
    assert!(security["total"].as_u64().unwrap() <= sent.forged + sent.replayed + sent.misaddressed);
    // Nothing forged was accepted: ledger, frames and outcomes equal the quiet run's.
    assert_unchanged(&quiet, &attacked);
    assert_eq!(json(&quiet.join("report.json"))["security"]["rejected"]["total"], 0);
}
