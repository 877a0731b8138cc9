//! Constant-rate video for training data: frame `k` is shown at exactly `k / fps` seconds
//! (readers such as LeRobot's look frames up by `k / fps` with a 0.1 ms tolerance). Rows come
//! at the control rate and camera images more slowly, so most frames repeat the previous
//! image: a repeat is a picture of skipped macroblocks (an exact copy, no encode), and only
//! each distinct image is encoded.
//!
//! An episode is encoded on its own ([`ClipEncoder`], starting with an IDR) so episodes can be
//! encoded in parallel; [`ConstantRateMp4`] then appends the clips, in order, into one file.

use std::io::Cursor;

use bytes::Bytes;
use mp4::{Mp4Sample, Mp4Writer};
use openh264::encoder::{Complexity, Encoder};
use openh264::formats::YUVBuffer;

use crate::h264::Params;
use crate::mp4_writer::{TRACK, avcc, encode, encode_err, encoded_size, h264_encoder, i420, start_mp4};
use crate::{MediaError, RgbFrame};

/// Quantiser range of training video. At the range of trial videos a 128×96 frame differs from
/// the camera's by about 3 levels on average, more than an arm's motion changes it between
/// frames, and a policy trained on it learns the artifacts; at this range the difference is
/// near the recording's own JPEG error.
const TRAINING_QP: (u8, u8) = (8, 14);

struct Sample {
    /// The slice NAL units, renumbered.
    slices: Vec<Vec<u8>>,
    /// An IDR's `idr_pic_id`.
    idr: Option<u32>,
}

/// One episode's video: its parameter sets and one sample per row.
pub struct Clip {
    width: u32,
    height: u32,
    sps: Vec<u8>,
    pps: Vec<u8>,
    params: Params,
    samples: Vec<Sample>,
}

impl Clip {
    pub fn frames(&self) -> u32 {
        self.samples.len() as u32
    }

    pub fn size(&self) -> (u32, u32) {
        (self.width, self.height)
    }
}

pub struct ClipEncoder {
    encoder: Encoder,
    width: u32,
    height: u32,
    /// Rows between key frames: a new image this long after the last IDR is encoded as one,
    /// and an image held twice as long is encoded again as one.
    keyframe_rows: u32,
    sps: Option<Vec<u8>>,
    pps: Option<Vec<u8>>,
    /// Read from the first picture's parameter sets.
    params: Option<Params>,
    /// The last image, encoded again when it is held long enough to need a key frame.
    last: Option<YUVBuffer>,
    samples: Vec<Sample>,
    /// Pictures since the last IDR: the next one's `frame_num`.
    since_idr: u32,
    idrs: u32,
    nal_ref_idc: u8,
}

impl ClipEncoder {
    /// Frames must all be `width`×`height` (odd sizes lose their last row/column).
    pub fn new(width: u32, height: u32, fps: u32) -> Result<Self, MediaError> {
        let (width, height) = encoded_size(width, height)?;
        let fps = fps.clamp(1, 1000);
        // Key frames are placed here, not by the encoder's own period. The quantiser, not the
        // search effort, sets the quality: the encoder's least effort keeps it (files no
        // larger, the same error bound in the FFmpeg read-back test) and costs less time.
        let encoder = h264_encoder(fps as f32, TRAINING_QP, 0, Complexity::Low)?;
        Ok(ClipEncoder {
            encoder,
            width,
            height,
            keyframe_rows: fps * 2,
            sps: None,
            pps: None,
            params: None,
            last: None,
            samples: Vec::new(),
            since_idr: 0,
            idrs: 0,
            nal_ref_idc: 3,
        })
    }

    /// The next row shows a new image.
    pub fn push(&mut self, frame: &RgbFrame) -> Result<(), MediaError> {
        let yuv = i420(frame, self.width, self.height)?;
        let keyframe = self.since_idr >= self.keyframe_rows;
        self.encode(yuv, keyframe)
    }

    /// The next row shows the previous image again.
    pub fn repeat(&mut self) -> Result<(), MediaError> {
        let (Some(params), Some(last)) = (&self.params, self.last.take()) else {
            return Err(MediaError::Encode("a repeat before the first image".into()));
        };
        if self.since_idr >= 2 * self.keyframe_rows {
            // A held image gets a key frame of its own, so seeking stays bounded.
            return self.encode(last, true);
        }
        let nal = params.skipped_picture(self.nal_ref_idc, self.since_idr);
        self.samples.push(Sample { slices: vec![nal], idr: None });
        self.since_idr += 1;
        self.last = Some(last);
        Ok(())
    }

    fn encode(&mut self, yuv: YUVBuffer, keyframe: bool) -> Result<(), MediaError> {
        if keyframe {
            self.encoder.force_intra_frame();
        }
        let picture = encode(&mut self.encoder, &yuv)?;
        self.last = Some(yuv);
        for (mine, theirs) in [(&mut self.sps, picture.sps), (&mut self.pps, picture.pps)] {
            match (mine.as_ref(), theirs) {
                (_, None) => {}
                (None, Some(set)) => *mine = Some(set),
                (Some(a), Some(b)) if *a == b => {}
                (Some(_), Some(_)) => return Err(MediaError::Encode("the encoder changed its parameter sets mid-clip".into())),
            }
        }
        let (Some(sps), Some(pps)) = (&self.sps, &self.pps) else {
            return Err(MediaError::Encode("the first frame carried no parameter sets".into()));
        };
        if picture.slices.is_empty() {
            return Err(MediaError::Encode("the encoder skipped a frame of a constant-rate video".into()));
        }
        if self.params.is_none() {
            let params = Params::parse(sps, pps)
                .ok_or_else(|| MediaError::Encode("the encoder's parameter sets are not ones this writer extends".into()))?;
            self.params = Some(params);
        }
        let params = self.params.as_ref().expect("read above");
        if picture.idr {
            self.since_idr = 0;
            self.idrs += 1;
        }
        let idr = picture.idr.then_some((self.idrs - 1) % 2);
        let slices = picture
            .slices
            .iter()
            .map(|nal| params.renumber(nal, self.since_idr, idr))
            .collect::<Option<Vec<_>>>()
            .ok_or_else(|| MediaError::Encode("the encoder wrote a slice this writer cannot renumber".into()))?;
        if let Some(first) = slices.first() {
            self.nal_ref_idc = (first[0] >> 5) & 3;
        }
        self.samples.push(Sample { slices, idr });
        self.since_idr += 1;
        Ok(())
    }

    pub fn finish(self) -> Result<Clip, MediaError> {
        let (Some(sps), Some(pps), Some(params)) = (self.sps, self.pps, self.params) else {
            return Err(MediaError::NoFrames);
        };
        Ok(Clip { width: self.width, height: self.height, sps, pps, params, samples: self.samples })
    }
}

/// Clips appended into one constant-rate MP4 file.
pub struct ConstantRateMp4 {
    fps: u32,
    writer: Option<Mp4Writer<Cursor<Vec<u8>>>>,
    sets: Option<(Vec<u8>, Vec<u8>)>,
    size: (u32, u32),
    frames: u32,
    /// The last sample's `idr_pic_id` if it was an IDR: two IDRs in a row must differ.
    last_idr: Option<u32>,
}

impl ConstantRateMp4 {
    pub fn new(fps: u32) -> Self {
        ConstantRateMp4 { fps: fps.clamp(1, 1000), writer: None, sets: None, size: (0, 0), frames: 0, last_idr: None }
    }

    pub fn frames(&self) -> u32 {
        self.frames
    }

    /// Appends `clip`'s frames after the file's. Every clip of a file must come from encoders
    /// of the same size and settings (the same parameter sets).
    pub fn append(&mut self, clip: Clip) -> Result<(), MediaError> {
        match &self.sets {
            None => {
                self.writer = Some(start_mp4(self.fps * 1000, clip.width, clip.height, clip.sps.clone(), clip.pps.clone())?);
                self.sets = Some((clip.sps.clone(), clip.pps.clone()));
                self.size = (clip.width, clip.height);
            }
            Some((sps, pps)) if *sps == clip.sps && *pps == clip.pps => {}
            Some(_) => {
                return Err(MediaError::Encode(format!(
                    "a clip of {}×{} does not continue a video of {}×{} (its parameter sets differ)",
                    clip.width, clip.height, self.size.0, self.size.1
                )));
            }
        }
        let writer = self.writer.as_mut().expect("started above");
        for mut sample in clip.samples {
            // Two IDRs in a row must differ in id. A clip alternates its own; a seam, or one
            // flipped here just before, can break that.
            if let (Some(id), Some(before)) = (sample.idr, self.last_idr)
                && id == before
            {
                let fresh = (id + 1) % 2;
                sample.slices = sample
                    .slices
                    .iter()
                    .map(|nal| clip.params.renumber(nal, 0, Some(fresh)))
                    .collect::<Option<Vec<_>>>()
                    .ok_or_else(|| MediaError::Encode("an IDR this writer cannot renumber".into()))?;
                sample.idr = Some(fresh);
            }
            let bytes = Bytes::from(avcc(&sample.slices));
            let start_time = u64::from(self.frames) * 1000;
            let mp4 = Mp4Sample { start_time, duration: 1000, rendering_offset: 0, is_sync: sample.idr.is_some(), bytes };
            writer.write_sample(TRACK, &mp4).map_err(encode_err)?;
            self.last_idr = sample.idr;
            self.frames += 1;
        }
        Ok(())
    }

    pub fn finish(self) -> Result<Vec<u8>, MediaError> {
        let mut writer = self.writer.ok_or(MediaError::NoFrames)?;
        writer.write_end().map_err(encode_err)?;
        Ok(writer.into_writer().into_inner())
    }
}
