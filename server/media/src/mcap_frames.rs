//! Camera frames out of an MCAP recording, one at a time (bounded memory): the sans-io reader
//! streams the file and only `foxglove.CompressedImage` JPEG messages of one camera are decoded.

use std::collections::HashMap;
use std::fs::File;
use std::io::Read;
use std::path::Path;

use base64::Engine;
use mcap::records::Record;
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};

use crate::{MediaError, RgbFrame};

const MAX_RECORD_BYTES: usize = 64 * 1024 * 1024;
/// Frames closer together than this are dropped (no player needs more than 60 fps).
const MIN_SPACING_NS: u64 = 1_000_000_000 / 60;

pub struct CameraFrames {
    file: File,
    reader: LinearReader,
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
    let options = LinearReaderOptions::default().with_record_length_limit(MAX_RECORD_BYTES).with_validate_chunk_crcs(true);
    Ok(CameraFrames {
        file: File::open(path)?,
        reader: LinearReader::new_with_options(options),
        cameras: HashMap::new(),
        videos: HashMap::new(),
        chosen: None,
        first_ns: None,
        last_ns: None,
        fps: 10.0,
    })
}

#[derive(serde::Deserialize)]
struct CompressedImage {
    format: String,
    data: String,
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
        while let Some(event) = self.reader.next_event() {
            let event = event.map_err(|e| MediaError::Recording(e.to_string()))?;
            let (opcode, data) = match event {
                LinearReadEvent::ReadRequest(need) => {
                    let n = self.file.read(self.reader.insert(need))?;
                    self.reader.notify_read(n);
                    continue;
                }
                LinearReadEvent::Record { opcode, data } => (opcode, data),
            };
            match mcap::parse_record(opcode, data).map_err(|e| MediaError::Recording(e.to_string()))? {
                Record::Channel(c) => {
                    if let Some(name) = c.topic.strip_prefix("/camera/").and_then(|t| t.strip_suffix("/rgb")) {
                        self.cameras.insert(c.id, name.to_owned());
                    } else if let Some(name) = c.topic.strip_prefix("/video/").and_then(|t| t.strip_suffix("/rgb")) {
                        self.videos.insert(c.id, name.to_owned());
                    }
                }
                Record::Metadata(m) if m.name == "episode" => {
                    if let Some(hz) = m.metadata.get("video_hz").and_then(|v| v.parse::<f32>().ok()).filter(|h| *h > 0.0 && *h <= 120.0) {
                        self.fps = hz;
                    }
                }
                Record::Message { header, data } => {
                    // Once a video channel is known, camera frames are not what is encoded.
                    let encoded = if self.videos.is_empty() { &self.cameras } else { &self.videos };
                    let Some(name) = encoded.get(&header.channel_id) else { continue };
                    match &self.chosen {
                        None => self.chosen = Some((header.channel_id, name.clone())),
                        Some((id, _)) if *id != header.channel_id => continue,
                        Some(_) => {}
                    }
                    let t = header.log_time;
                    if self.last_ns.is_some_and(|last| t < last.saturating_add(MIN_SPACING_NS)) {
                        continue;
                    }
                    let first = *self.first_ns.get_or_insert(t);
                    self.last_ns = Some(t);
                    let frame = decode_image_message(&data)?;
                    return Ok(Some(RgbFrame { t_ns: t - first, ..frame }));
                }
                _ => {}
            }
        }
        Ok(None)
    }
}

/// Decodes one `foxglove.CompressedImage` JSON message holding a JPEG (`t_ns` left 0).
pub fn decode_image_message(message: &[u8]) -> Result<RgbFrame, MediaError> {
    let image: CompressedImage =
        serde_json::from_slice(message).map_err(|e| MediaError::Image(format!("not a CompressedImage message: {e}")))?;
    if image.format != "jpeg" {
        return Err(MediaError::Image(format!("RGB images must be JPEG, not {:?}", image.format)));
    }
    let jpeg = base64::engine::general_purpose::STANDARD
        .decode(image.data.as_bytes())
        .map_err(|e| MediaError::Image(format!("image data is not base64: {e}")))?;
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
