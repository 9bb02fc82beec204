//! Recording and the live view end to end: a simulated run recorded as a
//! CARMEN log replays to the run's own trajectory; its MCAP file reads back
//! with the `mcap` crate's reader (channels, schemas, counts, time order);
//! a WebSocket client speaking `foxglove.websocket.v1` subscribes to a
//! running simulation's map and scan channels and decodes what it gets; and
//! recording changes nothing in the run.

use std::collections::{BTreeMap, HashMap};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use fusemap::hal::sample::{Pose2, Stamp};
use fusemap::io::tum;
use fusemap::record::foxglove::CHANNELS;
use fusemap::record::RecordOptions;
use fusemap::replay::{self, ReplayOptions};
use fusemap::runtime::live::LiveOptions;
use fusemap::runtime::simrun::{run_sim, SimOptions};
use fusemap::sim::World;

use crate::rig;

/// A run of the default world on `seed` into `dir/out`.
fn options(dir: &std::path::Path, duration_s: f64, seed: u64) -> SimOptions {
    rig::seeded(
        World::default_world().expect("default world"),
        duration_s,
        seed,
        dir.join("out"),
    )
}

fn max_distance(a: &[(Stamp, Pose2)], b: &[(Stamp, Pose2)]) -> f64 {
    a.iter()
        .zip(b)
        .map(|((_, p), (_, q))| (p.x_m - q.x_m).hypot(p.y_m - q.y_m))
        .fold(0.0, f64::max)
}

#[test]
fn a_recorded_sim_replays_to_its_own_trajectory_within_a_millimetre() {
    let dir = rig::scratch("live", "replay");
    let cfg = rig::sim_config();
    let mut opts = options(&dir, 45.0, 3);
    opts.record = RecordOptions {
        carmen_dir: Some(dir.join("rec")),
        // Small parts, so the replay reads a rotated log.
        max_file_bytes: 200 * 1024,
        ..RecordOptions::default()
    };
    let online = run_sim(&cfg, &opts).expect("sim");
    let rec = online.summary.record.clone().expect("a record report");
    assert_eq!(rec.dropped, 0);
    assert!(rec.carmen_parts >= 2, "{rec:?}");
    let run_dir = PathBuf::from(rec.carmen_dir.expect("run dir"));
    assert!(run_dir.ends_with("run-0001"), "{}", run_dir.display());

    let mut ro = ReplayOptions::new(&run_dir, &dir.join("replay"));
    ro.pipeline = cfg.pipeline_config();
    let s = replay::run(&ro, &AtomicBool::new(false)).expect("replay");
    assert_eq!(s.odometry, "records");
    assert_eq!(s.malformed_lines, 0);
    assert_eq!(s.unknown_lines, 0);
    let replayed = tum::read(&dir.join("replay/trajectory.tum")).expect("replayed trajectory");
    assert!(online.trajectory.len() > 150, "{}", online.trajectory.len());
    assert_eq!(replayed.len(), online.trajectory.len());
    // TUM files keep microseconds: the stamps agree to that.
    for ((a, _), (b, _)) in online.trajectory.iter().zip(&replayed) {
        assert!((a.0 - b.0).abs() < 1_000, "{a:?} {b:?}");
    }
    let d = max_distance(&online.trajectory, &replayed);
    assert!(d <= 1e-3, "replay differs by up to {d} m");
    // The sweeps were replayed too, and the fused map with them.
    assert_eq!(s.sonar_sweeps, online.pipeline.stats().sweeps);
}

#[test]
fn recording_and_the_live_view_change_nothing_in_the_run() {
    let dir = rig::scratch("live", "same");
    let cfg = rig::sim_config();
    let plain = run_sim(&cfg, &options(&dir.join("a"), 20.0, 5)).expect("plain");
    let mut opts = options(&dir.join("b"), 20.0, 5);
    opts.record = RecordOptions {
        carmen_dir: Some(dir.join("rec")),
        mcap: Some(dir.join("run.mcap")),
        live: Some(LiveOptions {
            listen: "127.0.0.1:0".parse().expect("addr"),
            ..LiveOptions::default()
        }),
        ..RecordOptions::default()
    };
    let recorded = run_sim(&cfg, &opts).expect("recorded");
    assert_eq!(plain.trajectory, recorded.trajectory);
    assert_eq!(plain.commands, recorded.commands);
    assert!(recorded.summary.record.expect("report").mcap_messages > 0);
}

/// Every message of an MCAP file: (topic, log time, data).
fn read_mcap(bytes: &[u8]) -> Vec<(String, u64, Vec<u8>)> {
    mcap::MessageStream::new(bytes)
        .expect("an MCAP file")
        .map(|m| {
            let m = m.expect("a message");
            (m.channel.topic.clone(), m.log_time, m.data.to_vec())
        })
        .collect()
}

#[test]
fn the_mcap_file_reads_back_with_every_channel_its_schema_and_counts_in_time_order() {
    let dir = rig::scratch("live", "mcap");
    let cfg = rig::sim_config();
    let mut opts = options(&dir, 30.0, 2);
    let file = dir.join("run.mcap");
    opts.record = RecordOptions {
        mcap: Some(file.clone()),
        ..RecordOptions::default()
    };
    let out = run_sim(&cfg, &opts).expect("sim");
    let bytes = std::fs::read(&file).expect("mcap file");
    let rec = out.summary.record.clone().expect("report");
    assert_eq!(rec.mcap_bytes, bytes.len() as u64);

    // The summary: one channel per topic, each with its Foxglove schema.
    let summary = mcap::Summary::read(&bytes)
        .expect("a summary")
        .expect("the file has one");
    let mut seen: BTreeMap<String, (String, String, String)> = BTreeMap::new();
    for ch in summary.channels.values() {
        let schema = ch.schema.as_ref().expect("a schema");
        seen.insert(
            ch.topic.clone(),
            (
                schema.name.clone(),
                schema.encoding.clone(),
                ch.message_encoding.clone(),
            ),
        );
        let text = std::str::from_utf8(&schema.data).expect("utf-8 schema");
        let v: serde_json::Value = serde_json::from_str(text).expect("a JSON schema");
        assert_eq!(v["title"], schema.name.as_str());
    }
    for c in &CHANNELS {
        assert_eq!(
            seen.get(c.topic),
            Some(&(
                c.schema_name.to_string(),
                "jsonschema".into(),
                "json".into()
            )),
            "{}",
            c.topic
        );
    }
    let stats = summary.stats.as_ref().expect("statistics");

    let messages = read_mcap(&bytes);
    assert_eq!(stats.message_count, messages.len() as u64);
    assert_eq!(rec.mcap_messages, messages.len() as u64);
    let mut count: HashMap<&str, u64> = HashMap::new();
    let mut last: HashMap<&str, u64> = HashMap::new();
    for (topic, t, data) in &messages {
        *count.entry(topic.as_str()).or_default() += 1;
        let prev = last.insert(topic.as_str(), *t);
        assert!(prev.is_none_or(|p| p <= *t), "{topic}: time goes back");
        let v: serde_json::Value = serde_json::from_slice(data).expect("JSON message");
        if let Some(ts) = v.get("timestamp") {
            let ns = ts["sec"].as_u64().expect("sec") * 1_000_000_000
                + ts["nsec"].as_u64().expect("nsec");
            assert_eq!(ns, *t, "{topic}: the log time is the message's time");
        }
    }
    let scans = out.summary.mapping.scans;
    assert_eq!(count["/scan"], scans);
    assert_eq!(count["/pose"], scans);
    assert_eq!(count["/sonar"], out.pipeline.stats().sweeps);
    assert!(count["/odom"] > scans, "{count:?}");
    assert_eq!(count["/tf"], scans);
    assert_eq!(count["/tf/odom"], count["/odom"]);
    // Maps at 1 Hz: one per second of the run, once the first scan is in.
    for m in ["/map/laser", "/map/fused"] {
        assert!((25..=31).contains(&count[m]), "{m}: {count:?}");
    }
    assert!(stats.message_start_time <= stats.message_end_time);

    // The last grid covers the map: its cells are the known ones.
    let (_, _, data) = messages
        .iter()
        .rev()
        .find(|(t, _, _)| t == "/map/laser")
        .expect("a laser map");
    let g: serde_json::Value = serde_json::from_slice(data).expect("grid");
    let cols = g["column_count"].as_u64().expect("columns") as usize;
    let cells = decode_base64(g["data"].as_str().expect("data"));
    assert_eq!(cells.len() % cols, 0);
    let occupied = cells.iter().filter(|&&c| (c as i8) > 65).count();
    let free = cells
        .iter()
        .filter(|&&c| (0..20).contains(&(c as i8)))
        .count();
    assert!(
        occupied > 100 && free > 1000,
        "{occupied} occupied, {free} free"
    );
    assert_eq!(g["fields"][0]["type"], 2, "int8 cells");
}

fn decode_base64(s: &str) -> Vec<u8> {
    let val = |c: u8| -> u32 {
        match c {
            b'A'..=b'Z' => u32::from(c - b'A'),
            b'a'..=b'z' => u32::from(c - b'a') + 26,
            b'0'..=b'9' => u32::from(c - b'0') + 52,
            b'+' => 62,
            b'/' => 63,
            _ => panic!("not base64: {c}"),
        }
    };
    let mut out = Vec::new();
    for q in s.as_bytes().chunks(4) {
        let pad = q.iter().filter(|&&c| c == b'=').count();
        let n = q
            .iter()
            .take(4 - pad)
            .enumerate()
            .fold(0u32, |n, (i, &c)| n | (val(c) << (18 - 6 * i)));
        for i in 0..(3 - pad) {
            out.push((n >> (16 - 8 * i)) as u8);
        }
    }
    out
}

type Ws = tungstenite::WebSocket<TcpStream>;

fn connect(addr: SocketAddr, subprotocol: Option<&str>) -> Result<Ws, String> {
    use tungstenite::client::IntoClientRequest;
    let mut req = format!("ws://{addr}/")
        .into_client_request()
        .map_err(|e| e.to_string())?;
    if let Some(p) = subprotocol {
        req.headers_mut()
            .insert("Sec-WebSocket-Protocol", p.parse().expect("header"));
    }
    let stream =
        TcpStream::connect_timeout(&addr, Duration::from_secs(1)).map_err(|e| e.to_string())?;
    stream
        .set_read_timeout(Some(Duration::from_secs(10)))
        .map_err(|e| e.to_string())?;
    let (ws, resp) = tungstenite::client::client(req, stream).map_err(|e| e.to_string())?;
    let chosen = resp
        .headers()
        .get("sec-websocket-protocol")
        .and_then(|v| v.to_str().ok())
        .map(str::to_string);
    if chosen.as_deref() != Some("foxglove.websocket.v1") {
        return Err(format!("the server chose {chosen:?}"));
    }
    Ok(ws)
}

fn free_port() -> SocketAddr {
    let l = TcpListener::bind("127.0.0.1:0").expect("bind");
    l.local_addr().expect("addr")
}

#[test]
fn a_websocket_client_subscribes_to_a_running_sims_map_and_scans() {
    let dir = rig::scratch("live", "ws");
    let addr = free_port();
    let stop = Arc::new(AtomicBool::new(false));
    let mut opts = options(&dir, 600.0, 4);
    opts.stop = Some(stop.clone());
    opts.record = RecordOptions {
        live: Some(LiveOptions {
            listen: addr,
            ..LiveOptions::default()
        }),
        ..RecordOptions::default()
    };
    let sim = std::thread::spawn(move || run_sim(&rig::sim_config(), &opts));
    // The sim stops whatever the client does.
    struct StopOnDrop(Arc<AtomicBool>);
    impl Drop for StopOnDrop {
        fn drop(&mut self) {
            self.0.store(true, Ordering::Release);
        }
    }
    let guard = StopOnDrop(stop.clone());

    let deadline = Instant::now() + Duration::from_secs(60);
    let mut ws = loop {
        match connect(addr, Some("foxglove.websocket.v1")) {
            Ok(ws) => break ws,
            Err(e) if Instant::now() < deadline => {
                let _ = e;
                std::thread::sleep(Duration::from_millis(50));
            }
            Err(e) => panic!("no live view on {addr}: {e}"),
        }
    };
    // A client that does not speak the protocol is turned away.
    let refused = connect(addr, None);
    assert!(
        refused.is_err(),
        "a client without the subprotocol was accepted"
    );

    let text = |ws: &mut Ws| -> serde_json::Value {
        match ws.read().expect("a message") {
            tungstenite::Message::Text(t) => serde_json::from_str(t.as_str()).expect("JSON"),
            m => panic!("expected text, got {m:?}"),
        }
    };
    let info = text(&mut ws);
    assert_eq!(info["op"], "serverInfo");
    let adv = text(&mut ws);
    assert_eq!(adv["op"], "advertise");
    let id_of = |topic: &str| -> u64 {
        let ch = adv["channels"]
            .as_array()
            .expect("channels")
            .iter()
            .find(|c| c["topic"] == topic)
            .unwrap_or_else(|| panic!("{topic} not advertised"));
        assert_eq!(ch["encoding"], "json");
        assert_eq!(ch["schemaEncoding"], "jsonschema");
        ch["id"].as_u64().expect("id")
    };
    let (map_id, scan_id) = (id_of("/map/laser"), id_of("/scan"));
    let sub = serde_json::json!({"op": "subscribe", "subscriptions": [
        {"id": 10, "channelId": map_id}, {"id": 11, "channelId": scan_id}]});
    ws.send(tungstenite::Message::text(sub.to_string()))
        .expect("subscribe");

    let (mut scans, mut maps) = (0, 0);
    let deadline = Instant::now() + Duration::from_secs(60);
    while (scans < 5 || maps < 2) && Instant::now() < deadline {
        let bin = match ws.read().expect("a message") {
            tungstenite::Message::Binary(b) => b,
            _ => continue,
        };
        assert_eq!(bin[0], 1, "message data");
        let sub_id = u32::from_le_bytes(bin[1..5].try_into().expect("4 bytes"));
        let t_ns = u64::from_le_bytes(bin[5..13].try_into().expect("8 bytes"));
        let v: serde_json::Value = serde_json::from_slice(&bin[13..]).expect("JSON payload");
        let ts = &v["timestamp"];
        let msg_ns =
            ts["sec"].as_u64().expect("sec") * 1_000_000_000 + ts["nsec"].as_u64().expect("nsec");
        assert_eq!(msg_ns, t_ns);
        match sub_id {
            10 => {
                let cols = v["column_count"].as_u64().expect("columns") as usize;
                let cells = decode_base64(v["data"].as_str().expect("data"));
                assert!(cols > 0 && cells.len().is_multiple_of(cols) && cells.len() > cols);
                assert_eq!(v["frame_id"], "map");
                maps += 1;
            }
            11 => {
                let n = v["ranges"].as_array().expect("ranges").len();
                assert_eq!(n, 361, "a 180° scan at 0.5°");
                assert_eq!(v["frame_id"], "laser");
                scans += 1;
            }
            other => panic!("a message for subscription {other}"),
        }
    }
    assert!(
        scans >= 5 && maps >= 2,
        "{scans} scans and {maps} maps in a minute"
    );
    drop(guard);
    let done = sim.join().expect("sim thread").expect("sim");
    let rec = done.summary.record.expect("report");
    assert!(rec.live_clients >= 1, "{rec:?}");
}

#[test]
fn a_client_that_stops_reading_is_skipped_then_dropped_and_publishing_never_waits() {
    use fusemap::record::foxglove::Channel;
    use fusemap::runtime::live::LiveServer;
    let opts = LiveOptions {
        listen: "127.0.0.1:0".parse().expect("addr"),
        max_clients: 2,
        client_buffer_bytes: 64 * 1024,
    };
    let server = LiveServer::start(&opts, &CHANNELS).expect("listen");
    let mut ws = connect(server.local_addr(), Some("foxglove.websocket.v1")).expect("connect");
    for _ in 0..2 {
        ws.read().expect("serverInfo and advertise");
    }
    let sub = serde_json::json!({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": 1}]});
    ws.send(tungstenite::Message::text(sub.to_string()))
        .expect("subscribe");
    // The client never reads again. 256 KiB messages for 7 s, far more than
    // the socket buffers and the client's 64 KiB hold.
    let payload: Arc<[u8]> = vec![b' '; 256 * 1024].into();
    let started = Instant::now();
    let mut slowest = Duration::ZERO;
    let mut n = 0u64;
    while started.elapsed() < Duration::from_secs(7) {
        let t = Instant::now();
        server.publish(Channel::Scan, n, payload.clone());
        slowest = slowest.max(t.elapsed());
        n += 1;
        std::thread::sleep(Duration::from_millis(2));
    }
    let stats = server.stop();
    assert!(
        slowest < Duration::from_millis(50),
        "publish took {slowest:?}"
    );
    assert_eq!(stats.clients, 1);
    assert!(stats.skipped > 0, "{stats:?}");
    assert_eq!(stats.stuck, 1, "{stats:?} after {n} messages");
    drop(ws);
}
