//! The writer and the reader agree: every channel an episode records reads back typed, with
//! its schema, counts, times and metadata; damaged and hostile files are refused with their
//! reason. (Outside readers, the Python `mcap` reader and PyAV, read the worker's recordings in
//! the end-to-end suite.)

use std::collections::BTreeMap;
use std::io::Cursor;

use portal_recording::messages::{JOINT_NAMES, finite};
use portal_recording::metadata::{self, EpisodeMetadata};
use portal_recording::reader::Contents;
use portal_recording::writer::RecordingWriter;
use portal_recording::{
    CompressedImage, EpisodeRecorder, Event, JointCommand, JointState, PolicyQuery, ReadError, ReadOptions, Reader, Reward, RgbdImage,
    TeleopCommand, Topic,
};

fn image() -> (Vec<u8>, Vec<u16>) {
    ((0..16 * 12 * 3).map(|i| (i * 7 % 251) as u8).collect(), (0..16 * 12).map(|i| 500 + i as u16 * 300).collect())
}

fn record(path: &std::path::Path) -> EpisodeMetadata {
    let (rgb, depth) = image();
    let frame = RgbdImage { width: 16, height: 12, rgb: &rgb, depth_mm: &depth };
    let mut rec = EpisodeRecorder::create(path).unwrap();
    for i in 0..30u64 {
        let t = i * 33_333_333;
        let q = [0.1 * i as f32, -0.5, 0.0, -2.0, 0.0, 1.6, 0.8];
        rec.joint_state(t, &q, 0.04).unwrap();
        if i % 3 == 0 {
            rec.video(t, "front", &frame).unwrap();
            rec.camera(t, "front", &frame).unwrap();
            rec.policy_query(t, 1.5, 8, None).unwrap();
        }
        let command = TeleopCommand { seq: Some(i), linear: [finite(0.1), finite(f32::NAN), None], deadman: true, ..Default::default() };
        rec.teleop_command(t, command).unwrap();
        rec.action(t, &q, 0.0).unwrap();
    }
    rec.reward(30 * 33_333_333, 12.5).unwrap();
    let meta: EpisodeMetadata =
        [(metadata::TASK, "pouring"), (metadata::TRIAL_ID, "7"), (metadata::CONTROL_HZ, "30")].into_iter().collect();
    rec.finish(meta.clone()).unwrap();
    meta
}

#[test]
fn every_recorded_channel_reads_back_typed() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("e.mcap");
    let written = record(&path);
    let mut reader = Reader::new(std::fs::File::open(&path).unwrap());
    let (mut schemas, mut counts) = (BTreeMap::new(), BTreeMap::<String, u64>::new());
    let (mut joints, mut commands, mut rewards, mut queries, mut teleop, mut images) = (vec![], vec![], vec![], vec![], vec![], vec![]);
    let (mut meta, mut statistics, mut last) = (None, None, 0);
    while let Some(event) = reader.next().unwrap() {
        match event {
            Event::Channel(c) => {
                schemas.insert(c.topic.to_string(), c.schema.clone());
            }
            Event::Message(m) => {
                assert!(m.log_time >= last, "log times never go backwards");
                last = m.log_time;
                *counts.entry(m.topic().to_string()).or_default() += 1;
                match m.topic() {
                    Topic::JointStates => joints.push(m.decode::<JointState>().unwrap()),
                    Topic::Command => commands.push(m.decode::<JointCommand>().unwrap()),
                    Topic::Reward => rewards.push(m.decode::<Reward>().unwrap()),
                    Topic::PolicyQuery => queries.push(m.decode::<PolicyQuery>().unwrap()),
                    Topic::TeleopCommand => teleop.push(m.decode::<TeleopCommand>().unwrap()),
                    Topic::CameraRgb(_) | Topic::CameraDepth(_) | Topic::VideoRgb(_) => {
                        let img: CompressedImage = m.decode().unwrap();
                        images.push((m.topic().clone(), img.format.to_string(), img.bytes().unwrap()));
                    }
                    Topic::Other(t) => panic!("unexpected topic {t}"),
                }
            }
            Event::Metadata { name, entries } => {
                assert_eq!(name, "episode");
                meta = Some(EpisodeMetadata::from(entries));
            }
            Event::Statistics { message_count } => statistics = Some(message_count),
        }
    }
    assert_eq!(schemas["/robot/joint_states"], "portal.JointState");
    assert_eq!(schemas["/robot/command"], "portal.JointCommand");
    assert_eq!(schemas["/task/reward"], "portal.Reward");
    assert_eq!(schemas["/policy/query"], "portal.PolicyQuery");
    assert_eq!(schemas["/teleop/command"], "portal.TeleopCommand");
    for camera in ["/camera/front/rgb", "/camera/front/depth", "/video/front/rgb"] {
        assert_eq!(schemas[camera], "foxglove.CompressedImage");
        assert_eq!(counts[camera], 10);
    }
    assert_eq!((counts["/robot/joint_states"], counts["/robot/command"], counts["/teleop/command"]), (30, 30, 30));
    assert_eq!(statistics, Some(counts.values().sum()), "the summary counts every message");
    assert_eq!(meta, Some(written.clone()));
    let counts: BTreeMap<String, u64> = counts;
    let contents = Contents::read(Cursor::new(std::fs::read(&path).unwrap())).unwrap();
    assert_eq!((contents.counts(), contents.statistics, contents.metadata), (counts, statistics, Some(written)));
    // Chunked with zstd, indexed, with a summary: what readers that seek need.
    let bytes = std::fs::read(&path).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary section");
    assert!(!summary.chunk_indexes.is_empty() && summary.chunk_indexes.iter().all(|c| c.compression == "zstd"));

    let q5 = joints[5].joints().unwrap();
    assert_eq!(q5, [0.5, -0.5, 0.0, -2.0, 0.0, 1.6, 0.8]);
    assert_eq!((joints[5].gripper as f32, joints[5].name.len(), &joints[5].name[0]), (0.04, 7, &JOINT_NAMES[0].to_owned()));
    assert_eq!(joints[5].timestamp.sec * 1_000_000_000 + joints[5].timestamp.nsec, 5 * 33_333_333);
    assert_eq!(commands[29].joints().unwrap()[0], 0.1 * 29.0);
    assert_eq!((rewards.len(), rewards[0].grams as f32), (1, 12.5));
    assert_eq!((queries.len(), queries[0].actions, queries[0].latency_ms), (10, 8, 1.5));
    assert_eq!((teleop[3].seq, teleop[3].linear, teleop[3].deadman), (Some(3), [Some(f64::from(0.1f32)), None, None], true));
    // Depth comes back exactly: a 16-bit PNG, big-endian samples.
    let (_, depth) = image();
    let png = images.iter().find(|(t, _, _)| *t == Topic::CameraDepth("front".into())).unwrap();
    assert_eq!(png.1, "png");
    let mut decoder = png::Decoder::new(Cursor::new(png.2.clone())).read_info().unwrap();
    let mut buf = vec![0; decoder.output_buffer_size().unwrap()];
    decoder.next_frame(&mut buf).unwrap();
    let back: Vec<u16> = buf.chunks_exact(2).map(|b| u16::from_be_bytes([b[0], b[1]])).collect();
    assert_eq!(back, depth);
    assert!(
        images
            .iter()
            .filter(|(t, _, _)| matches!(t, Topic::CameraRgb(_) | Topic::VideoRgb(_)))
            .all(|(_, f, b)| f == "jpeg" && b.starts_with(&[0xFF, 0xD8]))
    );
}

#[test]
fn damaged_and_hostile_recordings_are_refused_with_their_reason() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("e.mcap");
    record(&path);
    let good = std::fs::read(&path).unwrap();
    let read_all = |bytes: &[u8], options: ReadOptions| -> Result<u64, ReadError> {
        let mut r = Reader::with_options(bytes, options);
        let mut n = 0;
        while r.next_message()?.is_some() {
            n += 1;
        }
        Ok(n)
    };
    assert_eq!(read_all(&good, ReadOptions::default()).unwrap(), 131);
    assert!(matches!(read_all(&good[..good.len() / 2], ReadOptions::default()), Err(ReadError::Truncated | ReadError::Invalid(_))));
    assert!(matches!(read_all(b"hello world", ReadOptions::default()), Err(ReadError::Invalid(_) | ReadError::Truncated)));
    let mut flipped = good.clone();
    let middle = good.len() / 3;
    flipped[middle] ^= 1;
    let err = read_all(&flipped, ReadOptions::default()).unwrap_err();
    assert!(matches!(err, ReadError::Invalid(_)), "{err}");
    let err = read_all(&good, ReadOptions { max_record_bytes: 1024, ..Default::default() }).unwrap_err();
    assert!(err.to_string().starts_with("not a valid MCAP file"), "{err}");

    // A file with more channels than a recording has is refused before they are all read.
    let many = dir.path().join("many.mcap");
    let mut w = RecordingWriter::new(std::io::BufWriter::new(std::fs::File::create(&many).unwrap())).unwrap();
    for i in 0..40 {
        let img = CompressedImage::new(0, String::new(), "jpeg", &[1]);
        w.write(&Topic::CameraRgb(format!("c{i}")), 0, &img).unwrap();
        w.write(&Topic::CameraDepth(format!("c{i}")), 0, &img).unwrap();
    }
    w.finish(EpisodeMetadata::new()).unwrap();
    let err = read_all(&std::fs::read(&many).unwrap(), ReadOptions::default()).unwrap_err();
    assert!(matches!(err, ReadError::TooManyChannels(64)), "{err}");
    // Unknown topics are not written.
    let mut w = RecordingWriter::new(Cursor::new(Vec::new())).unwrap();
    assert!(w.write(&Topic::Other("/x".into()), 0, &0).is_err());
}
