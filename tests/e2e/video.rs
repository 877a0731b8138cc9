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
    let (id, width, height, timescale, count) = (*id, u32::from(track.width()), u32::from(track.height()), u64::from(track.timescale()), track.sample_count());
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
