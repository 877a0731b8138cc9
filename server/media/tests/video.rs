//! Videos are read back with an independent reader (the `mp4` crate's parser) and decoded with
//! OpenH264's decoder; frames must come back close to what went in.

use std::io::Cursor;

use portal_media::{Mp4Encoder, RgbFrame, mp4_from_mcap};
use portal_recording::writer::RecordingWriter;
use portal_recording::{CompressedImage, EpisodeMetadata, Topic};

/// A moving gradient, so consecutive frames differ and P-frames carry real motion.
fn frame(i: u32, w: u32, h: u32) -> RgbFrame {
    let mut rgb = Vec::with_capacity((w * h * 3) as usize);
    for y in 0..h {
        for x in 0..w {
            rgb.extend_from_slice(&[((x + i * 4) % 256) as u8, ((y * 2) % 256) as u8, 128]);
        }
    }
    RgbFrame { t_ns: u64::from(i) * 100_000_000, width: w, height: h, rgb }
}

/// Decodes every sample; returns (width, height, frames decoded, last frame RGB).
fn decode(bytes: &[u8]) -> (u32, u32, Vec<u64>, Vec<u8>) {
    let mut reader = mp4::Mp4Reader::read_header(Cursor::new(bytes), bytes.len() as u64).expect("an MP4 file");
    assert_eq!(reader.ftyp.major_brand.to_string(), "isom");
    let (id, track) = reader.tracks().iter().next().map(|(id, t)| (*id, t)).expect("one track");
    assert_eq!(track.media_type().unwrap(), mp4::MediaType::H264, "codec");
    let (w, h) = (u32::from(track.width()), u32::from(track.height()));
    let avcc = &track.trak.mdia.minf.stbl.stsd.avc1.as_ref().expect("avc1 sample entry").avcc;
    let sps = avcc.sequence_parameter_sets[0].bytes.clone();
    let pps = avcc.picture_parameter_sets[0].bytes.clone();
    let count = track.sample_count();
    let mut decoder = openh264::decoder::Decoder::new().unwrap();
    let annexb = |nal: &[u8]| [&[0u8, 0, 0, 1][..], nal].concat();
    decoder.decode(&[annexb(&sps), annexb(&pps)].concat()).unwrap();
    let (mut times, mut rgb) = (Vec::new(), vec![0u8; (w * h * 3) as usize]);
    for i in 1..=count {
        let sample = reader.read_sample(id, i).unwrap().expect("sample");
        times.push(sample.start_time);
        if i == 1 {
            assert!(sample.is_sync, "the first sample is a key frame");
        }
        let mut packet = Vec::new();
        let mut rest = &sample.bytes[..];
        while rest.len() >= 4 {
            let n = u32::from_be_bytes(rest[..4].try_into().unwrap()) as usize;
            packet.extend_from_slice(&annexb(&rest[4..4 + n]));
            rest = &rest[4 + n..];
        }
        if let Some(image) = decoder.decode(&packet).expect("decodes") {
            image.write_rgb8(&mut rgb);
        }
    }
    (w, h, times, rgb)
}

#[test]
fn frames_round_trip_through_h264_in_mp4() {
    let mut enc = Mp4Encoder::new(128, 96, 10.0).unwrap();
    for i in 0..30 {
        enc.push(&frame(i, 128, 96)).unwrap();
    }
    let (bytes, info) = enc.finish().unwrap();
    assert_eq!((info.width, info.height, info.frames, info.codec.as_str()), (128, 96, 30, "h264"));
    assert!((info.duration_s - 3.0).abs() < 1e-3, "{info:?}");
    assert!((info.fps - 10.0).abs() < 0.01, "{info:?}");
    let (w, h, times, rgb) = decode(&bytes);
    assert_eq!((w, h), (128, 96));
    assert_eq!(times, (0..30).map(|i| i * 100).collect::<Vec<_>>(), "sample times in ms from frame times");
    let want = frame(29, 128, 96).rgb;
    let err = rgb.iter().zip(&want).map(|(a, b)| f64::from((*a as i32 - *b as i32).unsigned_abs())).sum::<f64>() / want.len() as f64;
    assert!(err < 12.0, "mean absolute error {err} per channel");
}

#[test]
fn odd_sizes_are_cropped_and_size_changes_refused() {
    let mut enc = Mp4Encoder::new(65, 49, 10.0).unwrap();
    enc.push(&frame(0, 65, 49)).unwrap();
    let err = enc.push(&frame(1, 80, 60)).unwrap_err();
    assert!(err.to_string().contains("changed size"), "{err}");
    let (bytes, info) = enc.finish().unwrap();
    assert_eq!((info.width, info.height), (64, 48));
    assert_eq!(decode(&bytes).0, 64);
    assert!(Mp4Encoder::new(8, 8, 10.0).is_err(), "too small for the encoder");
}

fn write_mcap(path: &std::path::Path, frames: &[RgbFrame], format: &'static str) {
    let file = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    let mut w = RecordingWriter::new(file).unwrap();
    for f in frames {
        let mut jpeg = Vec::new();
        jpeg_encoder::Encoder::new(&mut jpeg, 90).encode(&f.rgb, f.width as u16, f.height as u16, jpeg_encoder::ColorType::Rgb).unwrap();
        let t = 5_000_000_000 + f.t_ns;
        for camera in ["front", "wrist"] {
            w.write(&Topic::CameraRgb(camera.into()), t, &CompressedImage::new(t, String::new(), format, &jpeg)).unwrap();
        }
    }
    w.finish(EpisodeMetadata::new()).unwrap();
}

#[test]
fn an_mcap_recording_becomes_a_video_of_its_first_camera() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ep.mcap");
    // Uneven spacing: a frame 10 ms after another is dropped (over 60 fps), the rest keep their times.
    let mut frames: Vec<RgbFrame> = (0..20).map(|i| frame(i, 128, 96)).collect();
    frames.insert(5, RgbFrame { t_ns: frames[4].t_ns + 10_000_000, ..frame(99, 128, 96) });
    write_mcap(&path, &frames, "jpeg");
    let (bytes, info) = mp4_from_mcap(&path).unwrap();
    assert_eq!((info.camera.as_str(), info.frames, info.width), ("front", 20, 128));
    let (_, _, times, _) = decode(&bytes);
    assert_eq!(times.len(), 20);
    assert_eq!(times[19], 1900);
}

#[test]
fn recordings_without_usable_images_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("png.mcap");
    write_mcap(&path, &[frame(0, 32, 32)], "png");
    assert!(mp4_from_mcap(&path).unwrap_err().to_string().contains("must be JPEG"));
    write_mcap(&path, &[], "jpeg");
    assert!(matches!(mp4_from_mcap(&path), Err(portal_media::MediaError::NoFrames)));
    std::fs::write(&path, b"not an mcap file at all").unwrap();
    assert!(mp4_from_mcap(&path).is_err());
}
