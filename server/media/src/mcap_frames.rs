//! Camera frames out of a recording, one at a time (bounded memory): the recording crate's
//! streaming reader passes over the file and only the JPEG images of one camera are decoded.

use std::collections::HashMap;
use std::fs::File;
use std::io::BufReader;
use std::path::Path;

use portal_recording::{CompressedImage, Event, ReadOptions, Reader, Topic};

use crate::{MediaError, RgbFrame};

/// Frames closer together than this are dropped (no player needs more than 60 fps).
const MIN_SPACING_NS: u64 = 1_000_000_000 / 60;
/// The rate evaluation recordings use, for recordings that do not say theirs.
const DEFAULT_FPS: f32 = 10.0;

pub struct CameraFrames {
    reader: Reader<BufReader<File>>,
    /// channel id → camera name, for `/camera/<name>/rgb` channels.
    cameras: HashMap<u16, String>,
    /// The same for `/video/<name>/rgb`: frames recorded for people, not policies.
    videos: HashMap<u16, String>,
    chosen: Option<(u16, String)>,
    first_ns: Option<u64>,
    last_ns: Option<u64>,
    fps: f32,
}

/// Opens the recording. A recording with an evaluation video (`/video/<name>/rgb`, written
/// before the first camera frame) gives that; otherwise the first RGB camera that delivers an
/// image is the one encoded.
pub fn camera_frames(path: &Path) -> Result<CameraFrames, MediaError> {
    // The upload was checked whole on ingest, summary CRC included; here only what is read.
    let options = ReadOptions { check_summary_crc: false, ..ReadOptions::default() };
    Ok(CameraFrames {
        reader: Reader::with_options(BufReader::new(File::open(path)?), options),
        cameras: HashMap::new(),
        videos: HashMap::new(),
        chosen: None,
        first_ns: None,
        last_ns: None,
        fps: DEFAULT_FPS,
    })
}

impl CameraFrames {
    pub fn camera(&self) -> &str {
        self.chosen.as_ref().map(|(_, n)| n.as_str()).unwrap_or("")
    }

    /// The nominal rate: the recording's `video_hz` metadata if it came before the frames,
    /// else 10 Hz (the rate evaluation recordings use).
    pub fn fps(&self) -> f32 {
        self.fps
    }

    pub fn next_frame(&mut self) -> Result<Option<RgbFrame>, MediaError> {
        let recording = |e: portal_recording::ReadError| MediaError::Recording(e.to_string());
        while let Some(event) = self.reader.next().map_err(recording)? {
            match event {
                Event::Channel(c) => match &c.topic {
                    Topic::CameraRgb(name) => {
                        self.cameras.insert(c.id, name.clone());
                    }
                    Topic::VideoRgb(name) => {
                        self.videos.insert(c.id, name.clone());
                    }
                    _ => {}
                },
                Event::Metadata { name, entries } if name == portal_recording::topics::EPISODE_METADATA => {
                    if let Some(hz) = portal_recording::EpisodeMetadata::from(entries).video_hz() {
                        self.fps = hz as f32;
                    }
                }
                Event::Message(m) => {
                    // Once a video channel is known, camera frames are not what is encoded.
                    let encoded = if self.videos.is_empty() { &self.cameras } else { &self.videos };
                    let Some(name) = encoded.get(&m.channel.id) else { continue };
                    match &self.chosen {
                        None => self.chosen = Some((m.channel.id, name.clone())),
                        Some((id, _)) if *id != m.channel.id => continue,
                        Some(_) => {}
                    }
                    let t = m.log_time;
                    if self.last_ns.is_some_and(|last| t < last.saturating_add(MIN_SPACING_NS)) {
                        continue;
                    }
                    let first = *self.first_ns.get_or_insert(t);
                    self.last_ns = Some(t);
                    let image: CompressedImage =
                        m.decode().map_err(|e| MediaError::Image(format!("not a CompressedImage message: {e}")))?;
                    let frame = decode_jpeg(&image)?;
                    return Ok(Some(RgbFrame { t_ns: t - first, ..frame }));
                }
                _ => {}
            }
        }
        Ok(None)
    }
}

/// Decodes one recorded JPEG image (`t_ns` left 0).
pub fn decode_jpeg(image: &CompressedImage) -> Result<RgbFrame, MediaError> {
    if image.format != "jpeg" {
        return Err(MediaError::Image(format!("RGB images must be JPEG, not {:?}", image.format)));
    }
    let jpeg = image.bytes().map_err(|e| MediaError::Image(format!("image data is not base64: {e}")))?;
    let options = zune_core::options::DecoderOptions::default()
        .jpeg_set_out_colorspace(zune_core::colorspace::ColorSpace::RGB)
        .set_max_width(4096)
        .set_max_height(4096);
    let mut decoder = zune_jpeg::JpegDecoder::new_with_options(std::io::Cursor::new(&jpeg), options);
    let rgb = decoder.decode().map_err(|e| MediaError::Image(e.to_string()))?;
    let info = decoder.info().ok_or_else(|| MediaError::Image("no image header".into()))?;
    let (width, height) = (u32::from(info.width), u32::from(info.height));
    if rgb.len() != (width * height * 3) as usize {
        return Err(MediaError::Image(format!("{width}×{height} image decoded to {} bytes", rgb.len())));
    }
    Ok(RgbFrame { t_ns: 0, width, height, rgb })
}

/// Decodes one `foxglove.CompressedImage` JSON message holding a JPEG (`t_ns` left 0).
pub fn decode_image_message(message: &[u8]) -> Result<RgbFrame, MediaError> {
    let image: CompressedImage =
        serde_json::from_slice(message).map_err(|e| MediaError::Image(format!("not a CompressedImage message: {e}")))?;
    decode_jpeg(&image)
}
