//! The few H.264 syntax elements a constant-rate clip needs to rewrite (ITU-T H.264 §7.3):
//! a repeated camera image becomes a picture of skipped macroblocks, an exact copy of the
//! previous picture that costs a few bytes and no encode, and the encoder's own pictures are
//! renumbered around it. Only what OpenH264's Constrained Baseline streams use is supported;
//! [`Params::parse`] refuses anything else.

/// What a slice header depends on, from the stream's SPS and PPS.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Params {
    log2_max_frame_num: u32,
    pps_id: u32,
    deblocking_control: bool,
    macroblocks: u32,
}

/// Removes emulation-prevention bytes: NAL unit → RBSP (header byte included).
fn unescape(nal: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(nal.len());
    let mut zeros = 0;
    for &b in nal {
        if zeros >= 2 && b == 3 {
            zeros = 0;
            continue;
        }
        zeros = if b == 0 { zeros + 1 } else { 0 };
        out.push(b);
    }
    out
}

/// RBSP → NAL unit: no start-code prefix may appear inside.
fn escape(rbsp: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(rbsp.len() + rbsp.len() / 64 + 1);
    let mut zeros = 0;
    for &b in rbsp {
        if zeros >= 2 && b <= 3 {
            out.push(3);
            zeros = 0;
        }
        zeros = if b == 0 { zeros + 1 } else { 0 };
        out.push(b);
    }
    out
}

struct Bits<'a> {
    data: &'a [u8],
    at: usize,
}

impl<'a> Bits<'a> {
    fn new(data: &'a [u8]) -> Self {
        Bits { data, at: 0 }
    }

    fn bit(&mut self) -> Option<u32> {
        let byte = *self.data.get(self.at / 8)?;
        let b = (byte >> (7 - self.at % 8)) & 1;
        self.at += 1;
        Some(u32::from(b))
    }

    fn u(&mut self, n: u32) -> Option<u32> {
        (0..n).try_fold(0u32, |v, _| Some((v << 1) | self.bit()?))
    }

    fn ue(&mut self) -> Option<u32> {
        let mut zeros = 0;
        while self.bit()? == 0 {
            zeros += 1;
            if zeros > 31 {
                return None;
            }
        }
        Some(((1u64 << zeros) - 1 + u64::from(self.u(zeros)?)) as u32)
    }

    fn se(&mut self) -> Option<i32> {
        let k = self.ue()?;
        Some(if k % 2 == 1 { k.div_ceil(2) as i32 } else { -((k / 2) as i32) })
    }
}

#[derive(Default)]
struct Writer {
    out: Vec<u8>,
    bits: u32,
}

impl Writer {
    fn bit(&mut self, b: u32) {
        if self.bits.is_multiple_of(8) {
            self.out.push(0);
        }
        if b & 1 == 1 {
            *self.out.last_mut().expect("pushed above") |= 1 << (7 - self.bits % 8);
        }
        self.bits += 1;
    }

    fn u(&mut self, n: u32, v: u32) {
        for i in (0..n).rev() {
            self.bit(v >> i);
        }
    }

    fn ue(&mut self, v: u32) {
        let v = u64::from(v) + 1;
        let len = 64 - v.leading_zeros();
        self.u(len - 1, 0);
        for i in (0..len).rev() {
            self.bit((v >> i) as u32);
        }
    }

    fn byte(&mut self, b: u8) {
        let shift = self.bits % 8;
        if shift == 0 {
            self.out.push(b);
        } else {
            *self.out.last_mut().expect("a partial byte") |= b >> shift;
            self.out.push(b << (8 - shift));
        }
        self.bits += 8;
    }

    /// The stop bit and the zero bits up to the next byte.
    fn trailing(mut self) -> Vec<u8> {
        self.bit(1);
        self.out
    }
}

impl Params {
    /// Reads the SPS and PPS NAL units (without start codes). `None` for streams this module
    /// does not rewrite: anything but frame-only pictures with picture order from frame numbers
    /// (`pic_order_cnt_type` 2), CAVLC, one slice group, no weighted prediction.
    pub fn parse(sps: &[u8], pps: &[u8]) -> Option<Params> {
        let sps = unescape(sps);
        let mut r = Bits::new(sps.get(1..)?);
        let profile = r.u(8)?;
        r.u(16)?; // constraint flags, level
        r.ue()?; // seq_parameter_set_id
        if matches!(profile, 100 | 110 | 122 | 244 | 44 | 83 | 86 | 118 | 128 | 138 | 139 | 134 | 135) {
            return None; // chroma format and scaling lists: not what Constrained Baseline writes
        }
        let log2_max_frame_num = r.ue()? + 4;
        if r.ue()? != 2 {
            return None;
        }
        r.ue()?; // max_num_ref_frames
        r.u(1)?; // gaps_in_frame_num_value_allowed_flag
        let width_mbs = r.ue()? + 1;
        let height_mbs = r.ue()? + 1;
        if r.u(1)? != 1 {
            return None; // frame_mbs_only_flag
        }
        let pps = unescape(pps);
        let mut r = Bits::new(pps.get(1..)?);
        let pps_id = r.ue()?;
        r.ue()?; // seq_parameter_set_id
        let cabac = r.u(1)?;
        r.u(1)?; // bottom_field_pic_order_in_frame_present_flag: no fields here
        let slice_groups = r.ue()? + 1;
        r.ue()?; // num_ref_idx_l0_default_active_minus1
        r.ue()?; // num_ref_idx_l1_default_active_minus1
        let weighted = r.u(1)?;
        r.u(2)?; // weighted_bipred_idc: no B slices
        r.se()?;
        r.se()?;
        r.se()?; // pic_init_qp, pic_init_qs, chroma_qp_index_offset
        let deblocking_control = r.u(1)? == 1;
        r.u(1)?; // constrained_intra_pred_flag
        let redundant = r.u(1)?;
        if cabac != 0 || slice_groups != 1 || weighted != 0 || redundant != 0 {
            return None;
        }
        Some(Params { log2_max_frame_num, pps_id, deblocking_control, macroblocks: width_mbs * height_mbs })
    }

    fn frame_num(&self, n: u32) -> u32 {
        n & ((1 << self.log2_max_frame_num) - 1)
    }

    /// A reference P picture whose macroblocks are all skipped: every sample is the previous
    /// picture's (P_Skip with no coded neighbours has a zero motion vector and no residual).
    /// `frame_num` counts the reference pictures since the last IDR.
    pub fn skipped_picture(&self, nal_ref_idc: u8, frame_num: u32) -> Vec<u8> {
        let mut w = Writer::default();
        w.u(8, u32::from((nal_ref_idc.clamp(1, 3) << 5) | 1)); // a non-IDR slice
        w.ue(0); // first_mb_in_slice
        w.ue(5); // slice_type: P, every slice of the picture
        w.ue(self.pps_id);
        w.u(self.log2_max_frame_num, self.frame_num(frame_num));
        w.u(1, 0); // num_ref_idx_active_override_flag
        w.u(1, 0); // ref_pic_list_modification_flag_l0
        w.u(1, 0); // adaptive_ref_pic_marking_mode_flag: sliding window
        w.ue(0); // slice_qp_delta (se 0)
        if self.deblocking_control {
            w.ue(1); // disable_deblocking_filter_idc: nothing to filter
        }
        w.ue(self.macroblocks); // mb_skip_run: the whole picture
        escape(&w.trailing())
    }

    /// The slice NAL unit `nal` with its `frame_num` (and an IDR's `idr_pic_id`) replaced; the
    /// rest of the header and the slice data are copied bit for bit. `None` if it is not a
    /// slice this module can read.
    pub fn renumber(&self, nal: &[u8], frame_num: u32, idr_pic_id: Option<u32>) -> Option<Vec<u8>> {
        let rbsp = unescape(nal);
        let header = *rbsp.first()?;
        let idr = header & 0x1f == 5;
        if !matches!(header & 0x1f, 1 | 5) {
            return None;
        }
        let mut r = Bits::new(&rbsp[1..]);
        let mut w = Writer::default();
        w.u(8, u32::from(header));
        for _ in 0..3 {
            let v = r.ue()?; // first_mb_in_slice, slice_type, pic_parameter_set_id
            w.ue(v);
        }
        r.u(self.log2_max_frame_num)?;
        w.u(self.log2_max_frame_num, self.frame_num(frame_num));
        if idr {
            let old = r.ue()?;
            w.ue(idr_pic_id.unwrap_or(old) & 0xffff);
        }
        // The rest up to the stop bit, bit for bit; then a stop bit and alignment of its own,
        // since the header may have changed length.
        let body = &rbsp[1..];
        let last = body.iter().rposition(|&b| b != 0)?;
        let end = last * 8 + 7 - body[last].trailing_zeros() as usize;
        while r.at < end && !r.at.is_multiple_of(8) {
            w.bit(r.bit()?);
        }
        while r.at + 8 <= end {
            w.byte(body[r.at / 8]);
            r.at += 8;
        }
        while r.at < end {
            w.bit(r.bit()?);
        }
        let w_out = w.trailing();
        Some(escape(&w_out))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn escaping_round_trips_and_leaves_no_start_code_inside() {
        let rbsp = [0x65, 0, 0, 0, 0, 1, 0, 0, 2, 0, 0, 3, 7, 0, 0];
        let nal = escape(&rbsp);
        assert_eq!(unescape(&nal), rbsp);
        assert!(nal.windows(3).all(|w| !(w[0] == 0 && w[1] == 0 && w[2] <= 2)), "{nal:?}");
    }

    #[test]
    fn exp_golomb_codes_read_back() {
        let mut w = Writer::default();
        for v in [0, 1, 2, 7, 255, 65_535] {
            w.ue(v);
        }
        w.u(15, 12_345);
        let bytes = w.trailing();
        let mut r = Bits::new(&bytes);
        let read: Vec<u32> = (0..6).map(|_| r.ue().unwrap()).collect();
        assert_eq!((read, r.u(15).unwrap()), (vec![0, 1, 2, 7, 255, 65_535], 12_345));
    }
}
