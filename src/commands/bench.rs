//! `v2x bench transport` and `v2x bench codec`.
//!
//! transport: cross-process publish -> receive latency by payload size for
//! iceoryx2, zenoh (loopback TCP) and zenoh with shared memory, twice: from just before `publish_with`
//! (loan, zero, fill, seal, send) and "transport only" from just after the
//! seal (`publish_stamped`), each to the receiver's callback holding the
//! message; with `memcpy` of the same size and our own per-message O(n) work
//! (zeroing the loan, the keyed BLAKE3 MAC, and the xxh3 checksum it
//! replaced) measured beside it in the same run.
//!
//! codec: encode/decode throughput and ratio of every codec chain on real BEV
//! tensors (and raw points) produced by the simulator.

use anyhow::{Context, Result, bail};
use serde_json::{Value, json};
use std::io::{BufRead, BufReader, Write};
use std::path::PathBuf;
use std::process::{Command as Proc, Stdio};
use std::time::{Duration, Instant};
use transport::iox::TopicQos;
use transport::zenoh_peer::Endpoints;
use transport::{Node, TransportKind, topic_name};
use wire::Header;
use wire::auth::Sealer;

/// Payload sizes of the transport benchmark.
pub const SIZES: [usize; 4] = [64, 64 << 10, 1 << 20, 8 << 20];

fn unix_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// The middle value (upper middle for an even count) of timings; NaN when there are none.
pub(crate) fn median(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

/// How the models' convolutions are measured: one path, or both interleaved.
#[derive(Debug, Clone, clap::Args)]
pub struct KernelChoice {
    /// The models' convolutions: candle's conv2d or im2col + gemm.
    #[arg(long, value_enum, default_value = "fast")]
    pub kernels: perception::fast_conv::Kernels,
    /// Measure both kernel paths, interleaved in the same run, and print candle / fast.
    #[arg(long)]
    pub compare: bool,
}

pub(crate) fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((p * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len()) - 1]
}

fn summary(mut v: Vec<f64>) -> Value {
    v.sort_by(f64::total_cmp);
    json!({ "n": v.len(), "p50_us": percentile(&v, 0.5), "p95_us": percentile(&v, 0.95), "max_us": v.last().copied().unwrap_or(f64::NAN) })
}

/// Arguments of the hidden `v2x bench-peer` (the receiving side `v2x bench transport` spawns).
#[derive(Debug, Clone, clap::Args)]
pub struct PeerArgs {
    #[arg(long)]
    pub transport: String,
    #[arg(long, value_parser = |s: &str| u64::from_str_radix(s, 16))]
    pub run_id: u64,
    #[arg(long)]
    pub size: usize,
    #[arg(long)]
    pub count: usize,
    #[arg(long)]
    pub listen: Option<String>,
}

/// The receiving side (a separate process): prints `ready`, then one latency
/// (microseconds) per message, then exits after `count` messages.
pub fn peer(args: &PeerArgs) -> Result<()> {
    let (transport, run_id, size, count, listen) = (
        args.transport.as_str(),
        args.run_id,
        args.size,
        args.count,
        args.listen.clone(),
    );
    let kind = TransportKind::parse(transport).map_err(anyhow::Error::msg)?;
    let eps = Endpoints {
        listen: listen.into_iter().collect(),
        connect: vec![],
        tls: None,
    };
    let node = Node::open(kind, "v2x-bench-peer", &eps)?;
    let qos = TopicQos {
        publishers: 1,
        subscribers: 1,
        buffer: 4,
        max_payload: size.max(1),
    };
    let mut sub = node.subscriber(&[(topic_name(run_id, "bench/ping"), qos)])?;
    let mut out = std::io::stdout();
    writeln!(out, "ready")?;
    out.flush()?;
    let mut got = 0;
    while got < count {
        let mut lat = None;
        sub.receive_with(Duration::from_secs(10), &mut |_, _h, p| {
            let now = unix_ns();
            let sent = u64::from_le_bytes(p[..8].try_into().unwrap_or([0; 8]));
            lat = Some(now.saturating_sub(sent) as f64 / 1e3);
        })?;
        match lat {
            Some(l) => {
                writeln!(out, "{l}")?;
                got += 1;
            }
            None => bail!("bench peer: no message within 10 s ({got} of {count})"),
        }
    }
    out.flush()?;
    Ok(())
}

/// What a benchmark message's clock covers.
#[derive(Clone, Copy, PartialEq)]
enum Timed {
    /// Loan, zero, fill, seal, send: the whole publish path.
    Full,
    /// From just after the seal: the transport alone.
    TransportOnly,
    /// The transport alone, after the producer zeroed and hashed `usize`
    /// bytes of its own memory: every size then starts from the cache state
    /// an 8 MB message leaves, which isolates the transport's own size
    /// dependence from the producer's memory traffic.
    TransportOnlyAfterWork(usize),
}

fn run_pair(transport: &str, size: usize, count: usize, timed: Timed) -> Result<Value> {
    let kind = TransportKind::parse(transport).map_err(anyhow::Error::msg)?;
    let run_id = unix_ns() ^ size as u64;
    let ep = if kind.is_zenoh() {
        let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
        Some(format!("tcp/127.0.0.1:{port}"))
    } else {
        None
    };
    let exe = std::env::current_exe()?;
    let mut args = vec![
        "bench-peer".to_string(),
        "--transport".into(),
        transport.into(),
        "--run-id".into(),
        format!("{run_id:x}"),
    ];
    args.extend(["--size".into(), size.to_string(), "--count".into(), count.to_string()]);
    if let Some(ep) = &ep {
        args.extend(["--listen".into(), ep.clone()]);
    }
    let mut child = Proc::new(exe)
        .args(&args)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()?;
    let mut lines = BufReader::new(child.stdout.take().context("peer stdout")?).lines();
    let first = lines.next().context("bench peer exited before it was ready")??;
    if first != "ready" {
        bail!("bench peer: unexpected {first:?}");
    }
    let eps = Endpoints {
        listen: vec![],
        connect: ep.into_iter().collect(),
        tls: None,
    };
    let node = Node::open(kind, "v2x-bench", &eps)?;
    let qos = TopicQos {
        publishers: 1,
        subscribers: 1,
        buffer: 4,
        max_payload: size.max(1),
    };
    let mut publisher = node.publisher(&topic_name(run_id, "bench/ping"), qos, Sealer::new(bench_key(run_id)))?;
    std::thread::sleep(if kind.is_zenoh() {
        Duration::from_millis(1500)
    } else {
        Duration::from_millis(100)
    });
    let header = Header::new(run_id, 0, 0, 0, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
    let mut scratch = match timed {
        Timed::TransportOnlyAfterWork(bytes) => vec![0u8; bytes],
        _ => Vec::new(),
    };
    for _ in 0..count {
        // Stamp after the message is prepared and sealed: the transport alone.
        let stamp = &mut |p: &mut [u8]| p[..8].copy_from_slice(&unix_ns().to_le_bytes());
        match timed {
            Timed::Full => {
                let stamp = unix_ns();
                publisher.publish_with(header, size.max(8), &mut |p| {
                    p[..8].copy_from_slice(&stamp.to_le_bytes())
                })?;
            }
            Timed::TransportOnly => publisher.publish_stamped(header, size.max(8), &mut |_| {}, stamp)?,
            Timed::TransportOnlyAfterWork(_) => {
                let work = &mut |_: &mut [u8]| {
                    scratch.iter_mut().for_each(|b| *b = 0);
                    std::hint::black_box(xxhash_rust::xxh3::xxh3_64(&scratch));
                };
                publisher.publish_stamped(header, size.max(8), work, stamp)?
            }
        }
        // Keep messages apart so each measures latency, not queueing.
        std::thread::sleep(Duration::from_millis(if size >= 1 << 20 { 20 } else { 2 }));
    }
    let lat: Vec<f64> = lines
        .take(count)
        .map(|l| l.map_err(anyhow::Error::from).and_then(|l| Ok(l.parse::<f64>()?)))
        .collect::<Result<_>>()?;
    let status = child.wait()?;
    if !status.success() {
        bail!("bench peer ({transport}, {size} B) failed: {status}");
    }
    drop(publisher);
    drop(node);
    transport::remove_shm_leftovers("v2x-bench")?;
    Ok(summary(lat))
}

/// The key of the benchmark's stream (the peer does not check it: it
/// measures the transport).
fn bench_key(run_id: u64) -> wire::auth::StreamKey {
    wire::auth::RunSecret::from_bytes([0x5a; 32]).stream_key(run_id, wire::auth::Stream::Agent(0))
}

/// Time of work proportional to the size, per message, in this process:
/// memcpy, zeroing a buffer, the keyed BLAKE3 MAC of a message and the
/// xxh3 checksum it replaced.
fn local_costs(size: usize, reps: usize) -> Value {
    let src = vec![7u8; size];
    let mut dst = vec![0u8; size];
    let time = |f: &mut dyn FnMut()| median_us(reps, f);
    let memcpy = time(&mut || {
        dst.copy_from_slice(&src);
        std::hint::black_box(&dst);
    });
    let zero = time(&mut || {
        dst.iter_mut().for_each(|b| *b = 0);
        std::hint::black_box(&dst);
    });
    let hash = time(&mut || {
        std::hint::black_box(xxhash_rust::xxh3::xxh3_64(&src));
    });
    let key = bench_key(1);
    let header = Header::new(1, 0, 0, 0, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
    let mac = time(&mut || {
        std::hint::black_box(wire::auth::mac(&key, &header, &src));
    });
    json!({ "memcpy_p50_us": memcpy, "zero_p50_us": zero, "xxh3_p50_us": hash, "mac_p50_us": mac, "mac_over_xxh3": mac / hash })
}

/// Arguments of `v2x bench transport`.
#[derive(Debug, Clone, clap::Args)]
pub struct TransportBenchArgs {
    /// Messages per size (large sizes use at most 100).
    #[arg(long, default_value_t = 300)]
    pub count: usize,
    /// Write the figures as JSON here too.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// `v2x bench transport`.
pub fn transport(args: &TransportBenchArgs) -> Result<Value> {
    let count = args.count;
    let mut rows = Vec::new();
    for size in SIZES {
        let n = if size >= 1 << 20 { count.min(100) } else { count };
        let mut row = json!({ "size_bytes": size, "local": local_costs(size, 30) });
        for t in ["iceoryx2", "zenoh", "zenoh-shm"] {
            row[t] = run_pair(t, size, n, Timed::Full)?;
            row[format!("{t}_transport_only")] = run_pair(t, size, n, Timed::TransportOnly)?;
        }
        let largest = SIZES[SIZES.len() - 1];
        row["iceoryx2_transport_only_after_8mb_work"] =
            run_pair("iceoryx2", size, n, Timed::TransportOnlyAfterWork(largest))?;
        eprintln!("{row}");
        rows.push(row);
    }
    Ok(json!({ "machine_cores": std::thread::available_parallelism().map_or(0, |n| n.get()), "rows": rows }))
}

/// Arguments of `v2x bench codec`.
#[derive(Debug, Clone, clap::Args)]
pub struct CodecBenchArgs {
    #[arg(long, default_value = "scenarios/dair_like.toml")]
    pub scenario: PathBuf,
    #[arg(long, default_value_t = 10)]
    pub frames: u64,
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// `v2x bench codec`: every chain on BEV tensors and raw points of dair_like frames.
pub fn codec(args: &CodecBenchArgs) -> Result<Value> {
    let (scenario, frames) = (args.scenario.as_path(), args.frames);
    use wire::codec::{Chain, decode};
    use wire::{CodecId, DType};
    let s = sim::scenario::load(scenario, &[])?;
    let simulator = sim::Simulator::new(&s);
    let mut bevs = Vec::new();
    let mut points = Vec::new();
    for f in 0..frames {
        for a in 0..s.agents.len() {
            let cap = simulator.capture_agent_with(a, f, sim::capture::SensorSelection::LIDAR_ONLY);
            let out = agent::payload::Outgoing::new(
                &cap,
                1,
                &[
                    sim::scenario::PayloadKind::LidarBev,
                    sim::scenario::PayloadKind::RawPoints,
                ],
                Vec::new(),
            )?;
            let m = out.to_message();
            let (d, b) = m.tensor("bev").context("bev tensor")?;
            bevs.push((d.dims().to_vec(), b.to_vec()));
            let (d, b) = m.tensor("points").context("points tensor")?;
            points.push((d.dims().to_vec(), b.to_vec()));
        }
    }
    let chains: Vec<Vec<CodecId>> = vec![
        vec![CodecId::Lz4],
        vec![CodecId::Zlib],
        vec![CodecId::F16],
        vec![CodecId::F16, CodecId::Lz4],
        vec![CodecId::Int8],
        vec![CodecId::Int8, CodecId::Lz4],
        vec![CodecId::Int8, CodecId::Zlib],
    ];
    let mut rows = Vec::new();
    for (kind, tensors) in [("bev", &bevs), ("points", &points)] {
        let raw_total: usize = tensors.iter().map(|t| t.1.len()).sum();
        for stages in &chains {
            if kind == "points" && stages.contains(&CodecId::Int8) {
                continue; // per-channel int8 is meant for feature maps
            }
            for level in if stages.contains(&CodecId::Zlib) {
                vec![1, 6]
            } else {
                vec![6]
            } {
                let chain = Chain {
                    stages: stages.clone(),
                    zlib_level: level,
                };
                let t = Instant::now();
                let enc: Vec<Vec<u8>> = tensors
                    .iter()
                    .map(|(d, b)| chain.encode(b, DType::F32, d))
                    .collect::<Result<_, _>>()?;
                let t_enc = t.elapsed().as_secs_f64();
                let t = Instant::now();
                for ((d, _), e) in tensors.iter().zip(&enc) {
                    std::hint::black_box(decode(e, stages, DType::F32, d)?);
                }
                let t_dec = t.elapsed().as_secs_f64();
                let enc_total: usize = enc.iter().map(Vec::len).sum();
                let name = stages.iter().map(|c| c.name()).collect::<Vec<_>>().join("+");
                let row = json!({
                    "tensor": kind,
                    "chain": if stages.contains(&CodecId::Zlib) { format!("{name} (level {level})") } else { name },
                    "ratio": raw_total as f64 / enc_total as f64,
                    "encode_mb_s": raw_total as f64 / 1e6 / t_enc,
                    "decode_mb_s": raw_total as f64 / 1e6 / t_dec,
                    "raw_bytes_per_message": raw_total / tensors.len(),
                });
                eprintln!("{row}");
                rows.push(row);
            }
        }
    }
    Ok(json!({ "messages": bevs.len(), "rows": rows }))
}

/// Arguments of `v2x bench mac`.
#[derive(Debug, Clone, clap::Args)]
pub struct MacBenchArgs {
    /// Repetitions per size (the median is reported).
    #[arg(long, default_value_t = 50)]
    pub reps: usize,
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// `v2x bench mac`: per message of each transport benchmark size, in this
/// process: memcpy, zeroing, the keyed BLAKE3 MAC every message now
/// carries and the xxh3 checksum it replaced, with their ratio; and the
/// two ways a publisher could write a payload and MAC it: copy, then the
/// MAC (both cores), or the MAC fed each 64 KB piece right after copying
/// it, while it is in cache (one core: BLAKE3's incremental update); and
/// the whole iceoryx2 publish path of an existing payload (loan, copy
/// while authenticating on two threads, send: `Publisher::publish`).
pub fn mac(args: &MacBenchArgs) -> Result<Value> {
    let key = bench_key(1);
    let header = Header::new(1, 0, 0, 0, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
    let node = transport::iox::IoxNode::new("v2x-bench-mac")?;
    let run_id = unix_ns();
    let rows = SIZES
        .iter()
        .map(|&size| -> Result<Value> {
            let mut row = local_costs(size, args.reps);
            let src = vec![7u8; size];
            let mut dst = vec![0u8; size];
            let copy_then_mac = median_us(args.reps, &mut || {
                dst.copy_from_slice(&src);
                std::hint::black_box(wire::auth::mac(&key, &header, &dst));
            });
            let mac_while_copying = median_us(args.reps, &mut || {
                let mut m = wire::auth::MacState::new(&key);
                for (d, s) in dst.chunks_mut(64 << 10).zip(src.chunks(64 << 10)) {
                    d.copy_from_slice(s);
                    m.update(d);
                }
                std::hint::black_box(m.finish(&header));
            });
            let qos = TopicQos {
                publishers: 1,
                subscribers: 1,
                buffer: 1,
                max_payload: size,
            };
            let mut publisher = node.publisher(
                &topic_name(run_id, &format!("bench/mac/{size}")),
                qos,
                Sealer::new(key.clone()),
            )?;
            let mut failed = None;
            let publish = median_us(args.reps, &mut || {
                if let Err(e) = transport::Publisher::publish(&mut publisher, header, &src) {
                    failed = Some(e);
                }
            });
            if let Some(e) = failed {
                return Err(e.into());
            }
            // Pieces under the two-core threshold: the MAC on one core.
            let one_core = median_us(args.reps, &mut || {
                let mut m = wire::auth::MacState::new(&key);
                for piece in src.chunks(128 << 10) {
                    m.update(piece);
                }
                std::hint::black_box(m.finish(&header));
            });
            let memcpy = row["memcpy_p50_us"].as_f64().unwrap_or(f64::NAN);
            row["mac_one_core_p50_us"] = json!(one_core);
            row["iox_publish_p50_us"] = json!(publish);
            row["iox_publish_over_memcpy"] = json!(publish / memcpy);
            row["payload_bytes"] = json!(size);
            row["copy_then_mac_p50_us"] = json!(copy_then_mac);
            row["copy_then_mac_over_memcpy"] = json!(copy_then_mac / memcpy);
            row["mac_while_copying_64k_p50_us"] = json!(mac_while_copying);
            row["mac_while_copying_over_memcpy"] = json!(mac_while_copying / memcpy);
            Ok(row)
        })
        .collect::<Result<Vec<Value>>>()?;
    drop(node);
    transport::remove_shm_leftovers("v2x-bench")?;
    Ok(json!({ "rows": rows }))
}

/// Median wall time of `reps` calls of `f`, microseconds.
fn median_us(reps: usize, f: &mut dyn FnMut()) -> f64 {
    let mut v: Vec<f64> = (0..reps.max(1))
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e6
        })
        .collect();
    v.sort_by(f64::total_cmp);
    percentile(&v, 0.5)
}

/// Arguments of `v2x bench emulator`.
#[derive(Debug, Clone, clap::Args)]
pub struct EmulatorBenchArgs {
    #[arg(long, default_value_t = 30)]
    pub reps: usize,
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// `v2x bench emulator`: the channel emulator's own cost per message (validate,
/// encode, link model, release) for an 8 MB tensor, codec none and lz4.
pub fn emulator(args: &EmulatorBenchArgs) -> Result<Value> {
    let reps = args.reps;
    use channel_emulator::emulator::Emulator;
    use wire::{DType, Message, TensorSpec};
    let file = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/dair_like.toml");
    // 2 x 1024 x 1024 f32 = 8 MiB, 5% of cells set (a sparse BEV-like map).
    let values: Vec<u8> = (0..2 * 1024 * 1024u32)
        .flat_map(|i| (if i % 20 == 0 { (i % 7) as f32 } else { 0.0 }).to_le_bytes())
        .collect();
    let header = Header::new(9, 1, 0, 0, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
    let m = Message::build(
        header,
        wire::modality::LIDAR_BEV,
        &[(TensorSpec::raw("bev", DType::F32, &[2, 1024, 1024]), &values)],
    )?;
    let mut rows = Vec::new();
    for codec in ["[]", r#"["lz4"]"#] {
        let sets = vec![
            "channel.default.rate_mbps=100000".to_string(),
            "channel.default.latency_ms=0".into(),
            format!("channel.default.codec={codec}"),
        ];
        let s = sim::scenario::load(&file, &sets)?;
        let mut times = Vec::new();
        for rep in 0..reps {
            let mut e = Emulator::new(&s.resolved_channel(), s.world.seed, 9);
            let mut h = m.header;
            h.frame = rep as u64;
            let payload = m.payload.clone();
            let t = Instant::now();
            e.on_message_owned(0.0, &h, payload, 2).context("message rejected")?;
            e.drain();
            let out = e.poll().context("no outcome")?;
            std::hint::black_box(out);
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
        times.sort_by(f64::total_cmp);
        rows.push(json!({ "codec": codec, "payload_bytes": m.payload.len(), "p50_ms": percentile(&times, 0.5), "p95_ms": percentile(&times, 0.95) }));
    }
    Ok(json!({ "rows": rows }))
}
