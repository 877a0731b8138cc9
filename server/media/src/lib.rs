//! Evaluation videos. Submitters never get the low-level recording of a trial (TOTO §4.1), only
//! its reward and a video, so the video is derived on the server from the MCAP master: the RGB
//! camera frames are decoded and encoded as H.264 (Constrained Baseline, via OpenH264) in an
//! MP4 container that every browser's `<video>` element plays and seeks. Release exports use the
//! constant-rate clips of [`clip`], which encode each distinct camera image once.

mod clip;
mod h264;
mod mcap_frames;
mod mp4_writer;

pub use clip::{Clip, ClipEncoder, ConstantRateMp4};
pub use mcap_frames::{CameraFrames, camera_frames, decode_image_message, decode_jpeg};
pub use mp4_writer::Mp4Encoder;

pub use portal_protocol::api::VideoInfo;

#[derive(Debug, thiserror::Error)]
pub enum MediaError {
    #[error("the recording has no camera images")]
    NoFrames,
    #[error("reading the recording: {0}")]
    Recording(String),
    #[error("a camera image could not be decoded: {0}")]
    Image(String),
    #[error("encoding the video: {0}")]
    Encode(String),
    #[error(transparent)]
    Io(#[from] std::io::Error),
}

/// One decoded RGB frame, `t_ns` from the start of the recording.
pub struct RgbFrame {
    pub t_ns: u64,
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
}

/// At most this many frames go into one video (an hour at 10 Hz); longer recordings are cut.
pub const MAX_FRAMES: u32 = 36_000;

/// Encodes the preferred camera of the MCAP recording at `path` as an MP4 file.
pub fn mp4_from_mcap(path: &std::path::Path) -> Result<(Vec<u8>, VideoInfo), MediaError> {
    let mut frames = camera_frames(path)?;
    let mut encoder: Option<Mp4Encoder> = None;
    while let Some(frame) = frames.next_frame()? {
        let enc = match &mut encoder {
            Some(e) => e,
            None => encoder.insert(Mp4Encoder::new(frame.width, frame.height, frames.fps())?),
        };
        enc.push(&frame)?;
        if enc.frames() >= MAX_FRAMES {
            break;
        }
    }
    let encoder = encoder.ok_or(MediaError::NoFrames)?;
    let (bytes, mut info) = encoder.finish()?;
    info.camera = frames.camera().to_owned();
    Ok((bytes, info))
}
