//! Reading evaluation videos back with independent tools: the `mp4` crate's demuxer and
//! OpenH264's decoder.

use std::io::Cursor;

pub struct Decoded {
    pub width: u32,
    pub height: u32,
    pub frames: usize,
    pub duration_ms: u64,
    /// Mean luma of the last decoded frame.
    pub mean_luma: f64,
}

pub fn decode_mp4(bytes: &[u8]) -> Decoded {
    let mut reader = mp4::Mp4Reader::read_header(Cursor::new(bytes), bytes.len() as u64).expect("an MP4 container");
    assert_eq!(reader.tracks().len(), 1, "one video track");
    let (id, track) = reader.tracks().iter().next().expect("a track");
    assert_eq!(track.media_type().unwrap(), mp4::MediaType::H264, "H.264 codec");
    let avcc = &track.trak.mdia.minf.stbl.stsd.avc1.as_ref().expect("avc1 sample entry").avcc;
    let annexb = |nal: &[u8]| [&[0u8, 0, 0, 1][..], nal].concat();
    let params = [annexb(&avcc.sequence_parameter_sets[0].bytes), annexb(&avcc.picture_parameter_sets[0].bytes)].concat();
    let (id, width, height, timescale, count) =
        (*id, u32::from(track.width()), u32::from(track.height()), u64::from(track.timescale()), track.sample_count());
    let mut decoder = openh264::decoder::Decoder::new().unwrap();
    decoder.decode(&params).unwrap();
    let (mut frames, mut last_end, mut luma) = (0, 0, 0.0);
    for i in 1..=count {
        let sample = reader.read_sample(id, i).unwrap().expect("sample");
        last_end = sample.start_time + u64::from(sample.duration);
        let mut packet = Vec::new();
        let mut rest = &sample.bytes[..];
        while rest.len() >= 4 {
            let n = u32::from_be_bytes(rest[..4].try_into().unwrap()) as usize;
            packet.extend_from_slice(&annexb(&rest[4..4 + n]));
            rest = &rest[4 + n..];
        }
        if let Some(image) = decoder.decode(&packet).expect("every sample decodes") {
            use openh264::formats::YUVSource;
            let y = image.y();
            luma = y.iter().map(|v| f64::from(*v)).sum::<f64>() / y.len() as f64;
            frames += 1;
        }
    }
    Decoded { width, height, frames, duration_ms: last_end * 1000 / timescale, mean_luma: luma }
}

/// What `ffprobe` (FFmpeg, a reader this project did not write) says about a video.
#[derive(Debug)]
pub struct Probe {
    pub codec: String,
    pub width: u32,
    pub height: u32,
    pub frames: u32,
    pub duration_s: f64,
    pub fps: f64,
}

/// Probes an MP4 with `ffprobe` and decodes it whole with `ffmpeg`, which must report no
/// error. `None` when FFmpeg is not installed, unless `PORTAL_TEST_FFMPEG=required` (CI).
pub fn ffprobe(bytes: &[u8]) -> Option<Probe> {
    use std::process::Command;
    let required = std::env::var("PORTAL_TEST_FFMPEG").is_ok_and(|v| v == "required");
    if Command::new("ffprobe").arg("-version").output().is_err() {
        assert!(!required, "PORTAL_TEST_FFMPEG=required but ffprobe is not installed (apt-get install ffmpeg)");
        eprintln!("ffprobe not installed: skipping the FFmpeg check");
        return None;
    }
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("video.mp4");
    std::fs::write(&path, bytes).unwrap();
    let out = Command::new("ffprobe")
        .args(["-v", "error", "-count_frames", "-select_streams", "v:0", "-show_entries"])
        .arg("stream=codec_name,width,height,nb_read_frames,avg_frame_rate:format=duration")
        .args(["-of", "json"])
        .arg(&path)
        .output()
        .unwrap();
    assert!(out.status.success() && out.stderr.is_empty(), "ffprobe: {}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let s = &v["streams"][0];
    let num = |x: &serde_json::Value| x.as_str().and_then(|t| t.parse::<f64>().ok()).or_else(|| x.as_f64()).unwrap_or(f64::NAN);
    let fps = s["avg_frame_rate"]
        .as_str()
        .and_then(|r| r.split_once('/'))
        .map(|(a, b)| a.parse::<f64>().unwrap() / b.parse::<f64>().unwrap())
        .unwrap_or(f64::NAN);
    let decode = Command::new("ffmpeg").args(["-v", "error", "-i"]).arg(&path).args(["-f", "null", "-"]).output().unwrap();
    assert!(decode.status.success() && decode.stderr.is_empty(), "ffmpeg decode: {}", String::from_utf8_lossy(&decode.stderr));
    Some(Probe {
        codec: s["codec_name"].as_str().unwrap_or_default().to_owned(),
        width: s["width"].as_u64().unwrap_or(0) as u32,
        height: s["height"].as_u64().unwrap_or(0) as u32,
        frames: num(&s["nb_read_frames"]) as u32,
        duration_s: num(&v["format"]["duration"]),
        fps,
    })
}

/// A decoded frame's presentation time (s) and whether it is a key frame.
pub type FrameTime = (f64, bool);

/// Decodes an MP4 whole with `ffmpeg` into raw `yuv420p` frames, with each frame's
/// presentation time and whether it is a key frame, from `ffprobe`. `None` when FFmpeg is not
/// installed (see [`ffprobe`]).
pub fn ffmpeg_frames(bytes: &[u8], width: u32, height: u32) -> Option<(Vec<Vec<u8>>, Vec<FrameTime>)> {
    use std::process::Command;
    ffprobe(bytes)?;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("video.mp4");
    std::fs::write(&path, bytes).unwrap();
    let raw = Command::new("ffmpeg")
        .args(["-v", "error", "-i"])
        .arg(&path)
        .args(["-f", "rawvideo", "-pix_fmt", "yuv420p", "-"])
        .output()
        .unwrap();
    assert!(raw.status.success() && raw.stderr.is_empty(), "ffmpeg: {}", String::from_utf8_lossy(&raw.stderr));
    let size = (width * height * 3 / 2) as usize;
    assert_eq!(raw.stdout.len() % size, 0, "whole {width}×{height} frames");
    let frames = raw.stdout.chunks(size).map(<[u8]>::to_vec).collect();
    let times = Command::new("ffprobe")
        .args(["-v", "error", "-select_streams", "v:0", "-show_entries", "frame=pts_time,key_frame", "-of", "csv=p=0"])
        .arg(&path)
        .output()
        .unwrap();
    let times = String::from_utf8(times.stdout)
        .unwrap()
        .lines()
        .map(|l| {
            let (key, t) = l.trim().split_once(',').expect("key_frame,pts_time");
            (t.parse::<f64>().unwrap(), key == "1")
        })
        .collect();
    Some((frames, times))
}

/// A release video is made of one clip per episode, each distinct camera image encoded once
/// and a repeated one written as a picture of skipped macroblocks. FFmpeg (a decoder this
/// project did not write) must decode every row's frame at exactly `k / fps`, each repeat the
/// exact copy of the frame it repeats (unless it is a key frame: an image held for 4 s is
/// encoded again, so seeking stays bounded), each image close to the camera's, across clip
/// seams: a one-row clip between two others (two key frames in a row) and an image held 6 s.
#[test]
fn release_clips_decode_frame_for_frame_in_ffmpeg_with_repeats_exact() {
    use portal_media::{ClipEncoder, ConstantRateMp4, RgbFrame};
    let (w, h, fps) = (64u32, 48u32, 30u32);
    let image = |seed: u32| RgbFrame {
        t_ns: 0,
        width: w,
        height: h,
        rgb: (0..w * h).flat_map(|p| [((p % w) * 3 + seed * 7) as u8, ((p / w) * 4 + seed) as u8, (seed * 40) as u8]).collect(),
    };
    // Per clip: which image each row shows (a new number is a new image).
    let clips: Vec<Vec<u32>> = vec![
        (0..90).map(|k| k / 3).collect(),
        vec![100],
        std::iter::once(200).chain(std::iter::repeat_n(201, 180)).chain([202, 203]).collect(),
    ];
    let mut mp4 = ConstantRateMp4::new(fps);
    let mut rows = Vec::new();
    for clip in &clips {
        let mut enc = ClipEncoder::new(w, h, fps).unwrap();
        for (k, &img) in clip.iter().enumerate() {
            if k > 0 && clip[k - 1] == img {
                enc.repeat().unwrap()
            } else {
                enc.push(&image(img)).unwrap()
            }
            rows.push(img);
        }
        mp4.append(enc.finish().unwrap()).unwrap();
    }
    let bytes = mp4.finish().unwrap();
    let Some((frames, times)) = ffmpeg_frames(&bytes, w, h) else { return };
    assert_eq!((frames.len(), times.len()), (rows.len(), rows.len()), "one frame per row");
    for (k, (t, _)) in times.iter().enumerate() {
        assert!((t - k as f64 / f64::from(fps)).abs() < 1e-4, "frame {k} at {t} s");
    }
    let keys: Vec<usize> = times.iter().enumerate().filter(|(_, (_, key))| *key).map(|(k, _)| k).collect();
    // Each clip starts with one, the held image gets one 4 s on (the encoder adds its own at
    // scene changes), and none is more than 4 s from the next.
    assert!([0, 90, 91, 211].iter().all(|k| keys.contains(k)), "key frames {keys:?}");
    assert!(keys.windows(2).all(|w| w[1] - w[0] <= 4 * fps as usize), "key frames {keys:?}");
    for k in 1..rows.len() {
        if rows[k] == rows[k - 1] && !keys.contains(&k) {
            assert!(frames[k] == frames[k - 1], "row {k} repeats row {}: an exact copy", k - 1);
        }
    }
    // Luma against the camera's (BT.601 limited range): training quality, a few levels.
    for (k, &img) in rows.iter().enumerate() {
        let src = image(img);
        let luma: Vec<f64> =
            src.rgb.chunks(3).map(|p| 16.0 + 0.2568 * f64::from(p[0]) + 0.5041 * f64::from(p[1]) + 0.0979 * f64::from(p[2])).collect();
        let error = luma.iter().zip(&frames[k]).map(|(a, b)| (a - f64::from(*b)).abs()).sum::<f64>() / luma.len() as f64;
        assert!(error < 2.0, "row {k} (image {img}): mean luma error {error:.2}");
    }
}
