//! MCAP recording throughput against writing the same bytes raw, in one run.
//!
//! `cargo bench -p portal-recording --bench mcap_write [-- ROUNDS [STEPS...]]`. Payloads are a
//! recorded episode's messages (JSON: joint states, commands, base64 JPEG/PNG camera frames).
//! Three ways of writing them are timed, each ROUNDS times (median reported):
//! raw `BufWriter` of the payload bytes (the baseline), the mcap writer with zstd chunks, and
//! the full `EpisodeRecorder` path including JPEG/PNG encoding of the frames. STEPS are
//! episode lengths in 30 Hz control steps (default 285, a 9.5 s episode), one row each, so the
//! rows show how the cost grows with the episode.

use std::collections::BTreeMap;
use std::io::Write;
use std::time::Instant;

use mcap::records::MessageHeader;
use portal_protocol::Task;
use portal_recording::{EpisodeMetadata, EpisodeRecorder, RgbdImage};
use portal_sim::camera::{CameraConfig, render};
use portal_sim::{Conditions, Location, Sim};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// An episode as the worker records it: states and commands every step, a frame every third.
fn record(path: &std::path::Path, sim: &Sim, frame: &portal_sim::camera::RgbdFrame, steps: u64) {
    let mut rec = EpisodeRecorder::create(path).unwrap();
    for s in 0..steps {
        let t = s * 33_333_333;
        rec.joint_state(t, &sim.joints(), 1.0).unwrap();
        rec.action(t, &sim.joints(), 1.0).unwrap();
        if s % 3 == 0 {
            let image = RgbdImage { width: frame.width, height: frame.height, rgb: &frame.rgb, depth_mm: &frame.depth_mm };
            rec.camera(t, "front", &image).unwrap();
        }
    }
    rec.finish(EpisodeMetadata::new()).unwrap();
}

fn main() {
    let mut args = std::env::args().skip(1).filter_map(|a| a.parse::<u64>().ok());
    let rounds = args.next().unwrap_or(5) as usize;
    let mut lengths: Vec<u64> = args.collect();
    if lengths.is_empty() {
        lengths.push(285);
    }
    let dir = tempfile::tempdir().unwrap();
    // One episode's worth of frames and states.
    let c = Conditions::new(Task::Pouring, "white-square-bowl", "beans", Location::FrontLeft, 1);
    let sim = Sim::new(&c).unwrap();
    let frame = render(&sim, &CameraConfig::default());
    for steps in lengths {
        measure(dir.path(), &sim, &frame, steps, rounds);
    }
}

/// Times the three ways of writing an episode of `steps` control steps and prints one row.
fn measure(dir: &std::path::Path, sim: &Sim, frame: &portal_sim::camera::RgbdFrame, steps: u64, rounds: usize) {
    let frames = steps.div_ceil(3);

    // The payloads, as the recorder writes them.
    let path = dir.join("template.mcap");
    record(&path, sim, frame, steps);
    let bytes = std::fs::read(&path).unwrap();
    let messages: Vec<(u16, u64, Vec<u8>)> =
        mcap::MessageStream::new(&bytes).unwrap().map(|m| m.unwrap()).map(|m| (m.channel.id, m.log_time, m.data.into_owned())).collect();
    let payload: u64 = messages.iter().map(|m| m.2.len() as u64).sum();
    let mib = payload as f64 / (1024.0 * 1024.0);

    let (mut raw, mut mcap_t, mut full) = (Vec::new(), Vec::new(), Vec::new());
    for r in 0..rounds {
        let t0 = Instant::now();
        let mut w = std::io::BufWriter::new(std::fs::File::create(dir.join(format!("raw{r}"))).unwrap());
        for m in &messages {
            w.write_all(&m.2).unwrap();
        }
        // Flushed, not synced: neither the mcap writer nor the recorder syncs (a recording is
        // uploaded right after it is written).
        drop(w.into_inner().unwrap());
        raw.push(t0.elapsed().as_secs_f64());

        let t0 = Instant::now();
        let file = std::io::BufWriter::new(std::fs::File::create(dir.join(format!("m{r}.mcap"))).unwrap());
        let mut w = mcap::WriteOptions::new().compression(Some(mcap::Compression::Zstd)).create(file).unwrap();
        let schema = w.add_schema("x", "jsonschema", b"{}").unwrap();
        let mut ids = BTreeMap::new();
        for (seq, m) in messages.iter().enumerate() {
            let id = *ids.entry(m.0).or_insert_with(|| w.add_channel(schema, &format!("/t{}", m.0), "json", &BTreeMap::new()).unwrap());
            w.write_to_known_channel(&MessageHeader { channel_id: id, sequence: seq as u32, log_time: m.1, publish_time: m.1 }, &m.2)
                .unwrap();
        }
        w.finish().unwrap();
        drop(w);
        mcap_t.push(t0.elapsed().as_secs_f64());

        let t0 = Instant::now();
        record(&dir.join(format!("full{r}.mcap")), sim, frame, steps);
        full.push(t0.elapsed().as_secs_f64());
    }
    let (raw, mcap_t, full) = (median(raw), median(mcap_t), median(full));
    let file_kib = std::fs::metadata(dir.join("m0.mcap")).unwrap().len() as f64 / 1024.0;
    println!(
        "{} messages, {mib:.1} MiB of payload ({frames} frames at 128x96, {steps} steps); MCAP file {file_kib:.0} KiB (the frames repeat, so zstd compresses them far better than real video)",
        messages.len()
    );
    println!("raw write        {:8.1} MiB/s", mib / raw);
    println!("mcap (zstd)      {:8.1} MiB/s  = {:.2}x raw", mib / mcap_t, raw / mcap_t);
    println!("recorder (+jpeg) {:8.1} MiB/s  = {:.2}x raw; {:.1} ms per episode", mib / full, raw / full, full * 1e3);
}
