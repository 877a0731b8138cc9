//! RGB frames → H.264 (OpenH264) → MP4 (the `mp4` crate), and the pieces the constant-rate
//! clips of [`crate::clip`] share. A trial video's frame durations come from the frame
//! timestamps, so a recording with uneven frame spacing still plays in real time.

use std::io::Cursor;

use bytes::Bytes;
use mp4::{AvcConfig, MediaConfig, Mp4Config, Mp4Sample, Mp4Writer, TrackConfig, TrackType};
use openh264::OpenH264API;
use openh264::encoder::{Complexity, Encoder, EncoderConfig, FrameRate, FrameType, IntraFramePeriod, QpRange, RateControlMode};
use openh264::formats::YUVBuffer;

use crate::{MediaError, RgbFrame, VideoInfo};

/// Media time units per second.
const TIMESCALE: u32 = 1000;

pub struct Mp4Encoder {
    encoder: Encoder,
    writer: Option<Mp4Writer<Cursor<Vec<u8>>>>,
    width: u32,
    height: u32,
    fps: f32,
    /// Held back until the next frame's time gives its duration.
    pending: Option<Mp4Sample>,
    frames: u32,
    last_ms: u64,
}

/// BT.601 limited-range I420, the colour space decoders assume for an unflagged H.264 stream,
/// rounded (the encoder crate's own conversion truncates, darkening every frame by about 1.5
/// levels), with each chroma sample the mean of its 2×2 block. `w` and `h` are even. In fixed
/// point (coefficients × 2¹⁶, off by under 0.005 of a level): the exact formula's rounding
/// but for values that close to a half level.
fn rgb_to_i420(rgb: &[u8], w: usize, h: usize) -> Vec<u8> {
    // The coefficients × 2¹⁶.
    const Y: [i32; 3] = [16_829, 33_039, 6_416];
    const U: [i32; 3] = [-9_714, -19_070, 28_784];
    const V: [i32; 3] = [28_784, -24_103, -4_681];
    let dot = |c: [i32; 3], p: [i32; 3]| c[0] * p[0] + c[1] * p[1] + c[2] * p[2];
    let byte = |v: i32| v.clamp(0, 255) as u8;
    let mut out = vec![0u8; w * h + 2 * (w / 2) * (h / 2)];
    let (luma, chroma) = out.split_at_mut(w * h);
    let (us, vs) = chroma.split_at_mut((w / 2) * (h / 2));
    for (row, pixels) in luma.chunks_exact_mut(w).zip(rgb.chunks_exact(w * 3)) {
        for (y, p) in row.iter_mut().zip(pixels.chunks_exact(3)) {
            let p = [i32::from(p[0]), i32::from(p[1]), i32::from(p[2])];
            *y = byte((dot(Y, p) + (16 << 16) + (1 << 15)) >> 16);
        }
    }
    for j in 0..h / 2 {
        let (top, bottom) = (&rgb[2 * j * w * 3..][..w * 3], &rgb[(2 * j + 1) * w * 3..][..w * 3]);
        for i in 0..w / 2 {
            // The sum of the block's four pixels: the mean × 4, so the shift takes 2 more bits.
            let mut p = [0i32; 3];
            for line in [top, bottom] {
                for (c, sum) in p.iter_mut().enumerate() {
                    *sum += i32::from(line[6 * i + c]) + i32::from(line[6 * i + 3 + c]);
                }
            }
            us[j * (w / 2) + i] = byte((dot(U, p) + (128 << 18) + (1 << 17)) >> 18);
            vs[j * (w / 2) + i] = byte((dot(V, p) + (128 << 18) + (1 << 17)) >> 18);
        }
    }
    out
}

/// Quantiser range of videos people watch (trial videos): small files, artifacts acceptable.
const VIEWING_QP: (u8, u8) = (20, 30);
pub(crate) fn encode_err(e: impl std::fmt::Display) -> MediaError {
    MediaError::Encode(e.to_string())
}

/// One encoded picture: its parameter sets (an IDR repeats them) and its slice NAL units,
/// without start codes.
pub(crate) struct Picture {
    pub sps: Option<Vec<u8>>,
    pub pps: Option<Vec<u8>>,
    pub slices: Vec<Vec<u8>>,
    pub idr: bool,
}

/// An OpenH264 encoder at constant quality in `qp`, an IDR every `intra_period` frames (0: the
/// first only).
pub(crate) fn h264_encoder(fps: f32, qp: (u8, u8), intra_period: u32, complexity: Complexity) -> Result<Encoder, MediaError> {
    // Constant quality, no rate control: every frame is kept (rate control would drop frames
    // to meet a bitrate) and small camera images stay small files anyway.
    let config = EncoderConfig::new()
        .complexity(complexity)
        .max_frame_rate(FrameRate::from_hz(fps))
        .rate_control_mode(RateControlMode::Off)
        .qp(QpRange::new(qp.0, qp.1))
        .skip_frames(false)
        .intra_frame_period(IntraFramePeriod::from_num_frames(intra_period));
    Encoder::with_api_config(OpenH264API::from_source(), config).map_err(encode_err)
}

/// The size written for frames of `width`×`height`: even (odd sizes lose their last row or
/// column), within what the encoder takes.
pub(crate) fn encoded_size(width: u32, height: u32) -> Result<(u32, u32), MediaError> {
    let (width, height) = (width & !1, height & !1);
    if width < 16 || height < 16 || width > 4096 || height > 4096 {
        return Err(MediaError::Encode(format!("{width}×{height} is not a size this encoder takes (16 to 4096 pixels a side)")));
    }
    Ok((width, height))
}

/// `frame` as I420 at `width`×`height` (its encoded size), or why it does not fit.
pub(crate) fn i420(frame: &RgbFrame, width: u32, height: u32) -> Result<YUVBuffer, MediaError> {
    let (w, h) = (width as usize, height as usize);
    if frame.width & !1 != width || frame.height & !1 != height {
        return Err(MediaError::Encode(format!("the camera changed size from {width}×{height} to {}×{}", frame.width, frame.height)));
    }
    let cropped;
    let rgb: &[u8] = if frame.width as usize == w && frame.height as usize == h {
        &frame.rgb
    } else {
        let stride = frame.width as usize * 3;
        cropped = (0..h).flat_map(|y| frame.rgb[y * stride..y * stride + w * 3].iter().copied()).collect::<Vec<u8>>();
        &cropped
    };
    Ok(YUVBuffer::from_vec(rgb_to_i420(rgb, w, h), w, h))
}

pub(crate) fn encode(encoder: &mut Encoder, yuv: &YUVBuffer) -> Result<Picture, MediaError> {
    let stream = encoder.encode(yuv).map_err(encode_err)?;
    let mut picture = Picture { sps: None, pps: None, slices: Vec::new(), idr: stream.frame_type() == FrameType::IDR };
    for l in 0..stream.num_layers() {
        let layer = stream.layer(l).expect("layer index in range");
        for n in 0..layer.nal_count() {
            let nal = strip_start_code(layer.nal_unit(n).expect("nal index in range"));
            match nal.first().map(|b| b & 0x1f) {
                None => {}
                Some(7) => picture.sps = Some(nal.to_vec()),
                Some(8) => picture.pps = Some(nal.to_vec()),
                Some(_) => picture.slices.push(nal.to_vec()),
            }
        }
    }
    Ok(picture)
}

/// NAL units as an MP4 sample holds them: each after its 4-byte length.
pub(crate) fn avcc<'a>(nals: impl IntoIterator<Item = &'a Vec<u8>>) -> Vec<u8> {
    let mut out = Vec::new();
    for nal in nals {
        out.extend_from_slice(&(nal.len() as u32).to_be_bytes());
        out.extend_from_slice(nal);
    }
    out
}

/// An MP4 file with one H.264 track of `width`×`height` in `timescale` units per second.
pub(crate) fn start_mp4(
    timescale: u32,
    width: u32,
    height: u32,
    sps: Vec<u8>,
    pps: Vec<u8>,
) -> Result<Mp4Writer<Cursor<Vec<u8>>>, MediaError> {
    let brand = |s: &str| s.parse().expect("four-character brand");
    let config = Mp4Config {
        major_brand: brand("isom"),
        minor_version: 512,
        compatible_brands: vec![brand("isom"), brand("iso2"), brand("avc1"), brand("mp41")],
        timescale,
    };
    let mut writer = Mp4Writer::write_start(Cursor::new(Vec::new()), &config).map_err(encode_err)?;
    writer
        .add_track(&TrackConfig {
            track_type: TrackType::Video,
            timescale,
            language: "und".into(),
            media_conf: MediaConfig::AvcConfig(AvcConfig {
                width: width as u16,
                height: height as u16,
                seq_param_set: sps,
                pic_param_set: pps,
            }),
        })
        .map_err(encode_err)?;
    Ok(writer)
}

pub(crate) const TRACK: u32 = 1;

impl Mp4Encoder {
    /// Frames must all be `width`×`height` (odd sizes lose their last row/column).
    pub fn new(width: u32, height: u32, fps: f32) -> Result<Self, MediaError> {
        let (width, height) = encoded_size(width, height)?;
        let fps = if fps.is_finite() && fps > 0.0 { fps } else { 10.0 };
        // A key frame every 2 s keeps seeking fast.
        let encoder = h264_encoder(fps, VIEWING_QP, (fps * 2.0).round().max(1.0) as u32, Complexity::Medium)?;
        Ok(Self { encoder, writer: None, width, height, fps, pending: None, frames: 0, last_ms: 0 })
    }

    pub fn frames(&self) -> u32 {
        self.frames
    }

    pub fn push(&mut self, frame: &RgbFrame) -> Result<(), MediaError> {
        let yuv = i420(frame, self.width, self.height)?;
        let picture = encode(&mut self.encoder, &yuv)?;
        if self.writer.is_none() {
            let (Some(sps), Some(pps)) = (picture.sps, picture.pps) else {
                return Err(MediaError::Encode("the first frame carried no parameter sets".into()));
            };
            self.writer = Some(start_mp4(TIMESCALE, self.width, self.height, sps, pps)?);
        }
        if picture.slices.is_empty() {
            return Ok(()); // a skipped frame: the previous one is shown for longer
        }
        let ms = frame.t_ns / 1_000_000;
        let ms = if self.frames == 0 { 0 } else { ms.max(self.last_ms + 1) };
        self.flush_pending(ms)?;
        let bytes = Bytes::from(avcc(&picture.slices));
        self.pending = Some(Mp4Sample { start_time: ms, duration: 0, rendering_offset: 0, is_sync: picture.idr, bytes });
        self.last_ms = ms;
        self.frames += 1;
        Ok(())
    }

    fn flush_pending(&mut self, next_ms: u64) -> Result<(), MediaError> {
        if let Some(mut sample) = self.pending.take() {
            sample.duration = (next_ms - sample.start_time).clamp(1, u64::from(u32::MAX)) as u32;
            self.writer.as_mut().expect("started before the first sample").write_sample(TRACK, &sample).map_err(encode_err)?;
        }
        Ok(())
    }

    /// Finishes the file; the caller fills in [`VideoInfo::camera`].
    pub fn finish(mut self) -> Result<(Vec<u8>, VideoInfo), MediaError> {
        if self.frames == 0 {
            return Err(MediaError::NoFrames);
        }
        let end = self.last_ms + ((1000.0 / self.fps).round() as u64).max(1);
        self.flush_pending(end)?;
        let mut writer = self.writer.take().expect("frames were written");
        writer.write_end().map_err(encode_err)?;
        let bytes = writer.into_writer().into_inner();
        let duration_s = end as f32 / TIMESCALE as f32;
        // The rate actually achieved, which is what the player shows.
        let fps = (self.frames as f32 / duration_s * 10.0).round() / 10.0;
        Ok((
            bytes,
            VideoInfo {
                codec: "h264".into(),
                camera: String::new(),
                width: self.width,
                height: self.height,
                fps,
                frames: self.frames,
                duration_s,
            },
        ))
    }
}

fn strip_start_code(nal: &[u8]) -> &[u8] {
    nal.strip_prefix(&[0, 0, 0, 1]).or_else(|| nal.strip_prefix(&[0, 0, 1])).unwrap_or(nal)
}

#[cfg(test)]
mod tests {
    use super::rgb_to_i420;

    /// The formula in floating point, as the conversion was first written.
    fn exact(rgb: &[u8], w: usize, h: usize) -> Vec<f64> {
        let px = |x: usize, y: usize| {
            let i = (y * w + x) * 3;
            (f64::from(rgb[i]), f64::from(rgb[i + 1]), f64::from(rgb[i + 2]))
        };
        let mut out = Vec::new();
        for y in 0..h {
            for x in 0..w {
                let (r, g, b) = px(x, y);
                out.push(16.0 + 0.256_788 * r + 0.504_129 * g + 0.097_906 * b);
            }
        }
        let mut vs = Vec::new();
        for j in 0..h / 2 {
            for i in 0..w / 2 {
                let (mut r, mut g, mut b) = (0.0, 0.0, 0.0);
                for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                    let p = px(2 * i + dx, 2 * j + dy);
                    (r, g, b) = (r + p.0 / 4.0, g + p.1 / 4.0, b + p.2 / 4.0);
                }
                out.push(128.0 - 0.148_223 * r - 0.290_993 * g + 0.439_216 * b);
                vs.push(128.0 + 0.439_216 * r - 0.367_788 * g - 0.071_427 * b);
            }
        }
        out.extend(vs);
        out
    }

    #[test]
    fn fixed_point_colour_conversion_rounds_as_the_formula_does() {
        // The extremes and noise, in 2×2 blocks that differ.
        let (w, h) = (64usize, 48usize);
        let mut x = 0x9e37_79b9_u32;
        let rgb: Vec<u8> = (0..w * h * 3)
            .map(|i| match i % 7 {
                0 => 0,
                1 => 255,
                _ => {
                    x ^= x << 13;
                    x ^= x >> 17;
                    x ^= x << 5;
                    (x >> 24) as u8
                }
            })
            .collect();
        let fixed = rgb_to_i420(&rgb, w, h);
        let want = exact(&rgb, w, h);
        assert_eq!(fixed.len(), want.len());
        let mut off = 0;
        for (got, want) in fixed.iter().zip(&want) {
            let diff = (f64::from(*got) - want.clamp(0.0, 255.0)).abs();
            assert!(diff <= 0.5 + 1e-3, "{got} for {want}");
            off += usize::from(f64::from(*got) != want.clamp(0.0, 255.0).round());
        }
        assert!(off * 1000 <= want.len(), "{off} of {} values rounded the other way", want.len());
    }
}
