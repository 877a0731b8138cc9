//! The console's camera stream, encoded off the control thread: JPEG work never slows the
//! control rate (QA flags a take below 84 % of it). The control step hands over the newest
//! frame and moves on; a frame that arrives while the previous one is still being encoded is
//! skipped, as a slow link skips frames.

use std::sync::mpsc::{SyncSender, sync_channel};
use std::thread::JoinHandle;
use std::time::SystemTime;

use portal_protocol::teleop::FrameHeader;
use tokio::sync::watch;

/// Quality of the streamed camera JPEGs.
const STREAM_JPEG_QUALITY: u8 = 80;

/// One raw frame to stream: the camera's index, its size and its RGB bytes.
struct Raw {
    camera: u8,
    width: u16,
    height: u16,
    rgb: Vec<u8>,
    captured_us: u64,
}

pub struct FrameStream {
    tx: Option<SyncSender<Raw>>,
    encoder: Option<JoinHandle<()>>,
}

impl FrameStream {
    /// Streams into `out`, the session's frame channel (the newest encoded frame).
    pub fn start(out: watch::Sender<Option<Vec<u8>>>) -> FrameStream {
        let (tx, rx) = sync_channel::<Raw>(1);
        let encoder = std::thread::Builder::new()
            .name("teleop-frames".into())
            .spawn(move || {
                let mut sequence = 0u32;
                for raw in rx {
                    let mut jpeg = Vec::new();
                    let encoded = jpeg_encoder::Encoder::new(&mut jpeg, STREAM_JPEG_QUALITY).encode(
                        &raw.rgb,
                        raw.width,
                        raw.height,
                        jpeg_encoder::ColorType::Rgb,
                    );
                    if encoded.is_ok() {
                        sequence = sequence.wrapping_add(1);
                        let header = FrameHeader {
                            camera: raw.camera,
                            sequence,
                            captured_us: raw.captured_us,
                            width: raw.width,
                            height: raw.height,
                        };
                        out.send_replace(Some(header.encode(&jpeg)));
                    }
                }
                out.send_replace(None);
            })
            .ok();
        FrameStream { tx: encoder.is_some().then_some(tx), encoder }
    }

    /// Hands a frame over; skipped when the encoder is still busy with the previous one.
    pub fn offer(&self, camera: u8, width: u32, height: u32, rgb: &[u8]) {
        let (Some(tx), Ok(width), Ok(height)) = (&self.tx, u16::try_from(width), u16::try_from(height)) else { return };
        let captured_us = SystemTime::now().duration_since(SystemTime::UNIX_EPOCH).map(|d| d.as_micros() as u64).unwrap_or(0);
        // Full: the encoder is busy, this frame is skipped; disconnected: the session ends.
        let _ = tx.try_send(Raw { camera, width, height, rgb: rgb.to_vec(), captured_us });
    }
}

impl Drop for FrameStream {
    /// Ends the encoder once its last frame is out, and clears the stream.
    fn drop(&mut self) {
        self.tx.take();
        if let Some(encoder) = self.encoder.take() {
            let _ = encoder.join();
        }
    }
}
