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
