//! Which compressed pictures no other picture needs, read from the NAL unit headers of a parsed
//! H.264 or H.265 access unit before it is decoded.
//!
//! A picture that no output time falls on and that no other picture references can be left out
//! of decoding altogether: nothing shown changes. H.264 says so in each slice's `nal_ref_idc`
//! (0: not used for reference); H.265 in its NAL unit type (`TRAIL_N`, `TSA_N`, `STSA_N`,
//! `RADL_N`, `RASL_N` and the reserved even types below 16: not used for reference by pictures
//! of the same temporal sub-layer), which is safe to leave out when the picture is in the
//! highest sub-layer the stream has (no higher one can reference it).

use gstreamer as gst;

/// The codec of a parsed stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Codec {
    H264,
    H265,
}

/// How a parsed stream's access units are laid out, from its caps.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct Bitstream {
    codec: Codec,
    /// Length-prefixed NAL units (`avc`, `hvc1`, `hev1`) with this many length bytes; `None`:
    /// Annex B start codes (`byte-stream`).
    length_size: Option<usize>,
    /// H.265: the highest `TemporalId` of the stream (`sps_max_sub_layers_minus1`), from the
    /// `hvcC` record or an in-band SPS; `None` while unknown (nothing is left out then).
    max_temporal_id: Option<u8>,
}

impl Bitstream {
    /// The layout of a parsed H.264 or H.265 stream with `caps` (one access unit a buffer), or
    /// `None` for other streams and alignments.
    pub(crate) fn from_caps(caps: &gst::CapsRef) -> Option<Self> {
        let s = caps.structure(0)?;
        let codec = match s.name().as_str() {
            "video/x-h264" => Codec::H264,
            "video/x-h265" => Codec::H265,
            _ => return None,
        };
        if s.get::<&str>("alignment").ok() != Some("au") {
            return None;
        }
        let codec_data = s.get::<gst::Buffer>("codec_data").ok();
        let config = codec_data.as_ref().and_then(|b| b.map_readable().ok());
        let config = config.as_ref().map(|m| m.as_slice());
        let (length_size, max_temporal_id) = match (codec, s.get::<&str>("stream-format").ok()?) {
            (_, "byte-stream") => (None, None),
            // avcC: lengthSizeMinusOne in the low 2 bits of byte 4.
            (Codec::H264, "avc" | "avc3") => (Some(usize::from(config?.get(4)? & 3) + 1), None),
            // hvcC: byte 21 holds numTemporalLayers (3 bits; 0: unknown) and lengthSizeMinusOne.
            (Codec::H265, "hvc1" | "hev1") => {
                let b = *config?.get(21)?;
                let layers = (b >> 3) & 7;
                (Some(usize::from(b & 3) + 1), layers.checked_sub(1))
            }
            _ => return None,
        };
        Some(Self { codec, length_size, max_temporal_id })
    }

    /// Whether the access unit `au` is a picture that no other picture references (it can be
    /// left out of decoding). False for anything it cannot read, for reference and key
    /// pictures, and for access units of more than one layer or view. Reads in-band H.265
    /// SPSs to learn the stream's sub-layers.
    pub(crate) fn disposable(&mut self, au: &[u8]) -> bool {
        let mut vcl = false;
        let mut disposable = true;
        let mut malformed = false;
        let codec = self.codec;
        let mut max_tid = self.max_temporal_id;
        nal_units(au, self.length_size, &mut malformed, |nal| match codec {
            Codec::H264 => {
                let Some(&h) = nal.first() else { return };
                match h & 0x1f {
                    // Coded slices (1: non-IDR, 2-4: data partitions, 5: IDR).
                    t @ 1..=5 => {
                        vcl = true;
                        disposable &= t != 5 && (h >> 5) & 3 == 0;
                    }
                    // Prefix and extension NAL units of SVC and MVC: another layer or view.
                    14 | 20 | 21 => disposable = false,
                    _ => {}
                }
            }
            Codec::H265 => {
                let (Some(&h0), Some(&h1)) = (nal.first(), nal.get(1)) else { return };
                let (t, layer, tid) = ((h0 >> 1) & 0x3f, ((h0 & 1) << 5) | (h1 >> 3), (h1 & 7).wrapping_sub(1));
                if layer != 0 {
                    disposable = false;
                    return;
                }
                match t {
                    0..=31 => {
                        vcl = true;
                        // Sub-layer non-reference: the even types below 16.
                        let non_reference = t < 16 && t % 2 == 0;
                        disposable &= non_reference && max_tid == Some(tid);
                    }
                    // SPS: sps_max_sub_layers_minus1 in bits 1-3 of its first byte.
                    33 => {
                        if let Some(&b) = nal.get(2) {
                            max_tid = Some((b >> 1) & 7);
                        }
                    }
                    _ => {}
                }
            }
        });
        self.max_temporal_id = max_tid;
        vcl && disposable && !malformed
    }
}

/// Calls `each` with every NAL unit of `au` (length-prefixed with `length_size` bytes, or
/// Annex B); sets `malformed` when a length runs past the end.
fn nal_units(au: &[u8], length_size: Option<usize>, malformed: &mut bool, mut each: impl FnMut(&[u8])) {
    match length_size {
        Some(n) => {
            let mut rest = au;
            while !rest.is_empty() {
                if rest.len() < n {
                    *malformed = true;
                    return;
                }
                let len = rest[..n].iter().fold(0usize, |l, &b| (l << 8) | usize::from(b));
                rest = &rest[n..];
                if len > rest.len() {
                    *malformed = true;
                    return;
                }
                each(&rest[..len]);
                rest = &rest[len..];
            }
        }
        None => {
            // Each NAL unit starts after 00 00 01 (a 4-byte start code adds a leading zero, which
            // ends the unit before it as trailing zero bytes do).
            let starts: Vec<usize> =
                au.windows(3).enumerate().filter(|(_, w)| *w == [0, 0, 1]).map(|(i, _)| i + 3).collect();
            if starts.is_empty() {
                *malformed = true;
            }
            for (k, &s) in starts.iter().enumerate() {
                let end = starts.get(k + 1).map_or(au.len(), |&next| next - 3);
                each(&au[s..end.max(s)]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn avc(nals: &[&[u8]]) -> Vec<u8> {
        nals.iter().flat_map(|n| (n.len() as u32).to_be_bytes().into_iter().chain(n.iter().copied())).collect()
    }

    fn annex_b(nals: &[&[u8]]) -> Vec<u8> {
        nals.iter().flat_map(|n| [0u8, 0, 0, 1].into_iter().chain(n.iter().copied())).collect()
    }

    fn h264(length_size: Option<usize>) -> Bitstream {
        Bitstream { codec: Codec::H264, length_size, max_temporal_id: None }
    }

    #[test]
    fn h264_pictures_with_nal_ref_idc_zero_are_disposable() {
        // Access unit delimiter, SEI, then a non-reference slice (nal_ref_idc 0, type 1).
        let b = avc(&[&[0x09, 0x10], &[0x06, 0x05, 0x01], &[0x01, 0x9a, 0x22]]);
        assert!(h264(Some(4)).disposable(&b));
        assert!(h264(None).disposable(&annex_b(&[&[0x09, 0x10], &[0x01, 0x9a, 0x22]])));
        // A reference P slice (nal_ref_idc 2), and an IDR.
        assert!(!h264(Some(4)).disposable(&avc(&[&[0x41, 0x9a]])));
        assert!(!h264(Some(4)).disposable(&avc(&[&[0x65, 0x88]])));
        // A picture whose slices disagree is kept.
        assert!(!h264(Some(4)).disposable(&avc(&[&[0x01, 0x9a], &[0x21, 0x9a]])));
        // No slice at all, an MVC extension, a length past the end: kept.
        assert!(!h264(Some(4)).disposable(&avc(&[&[0x09, 0x10]])));
        assert!(!h264(Some(4)).disposable(&avc(&[&[0x01, 0x9a], &[0x14, 0x80]])));
        let mut cut = avc(&[&[0x01, 0x9a, 0x22]]);
        cut.truncate(5);
        assert!(!h264(Some(4)).disposable(&cut));
        // Start codes of three bytes, and trailing zeros, split units the same way.
        assert!(h264(None).disposable(&[0, 0, 1, 0x09, 0x10, 0, 0, 0, 1, 0x01, 0x9a, 0, 0]));
    }

    #[test]
    fn h265_sub_layer_non_reference_pictures_are_disposable_in_the_top_sub_layer() {
        // NAL unit header: type << 1, then layer 0 and TemporalId + 1.
        let nal = |t: u8, tid: u8| [t << 1, tid + 1, 0xaf];
        let mut one_layer = Bitstream { codec: Codec::H265, length_size: Some(4), max_temporal_id: Some(0) };
        assert!(one_layer.disposable(&avc(&[&nal(0, 0)]))); // TRAIL_N
        assert!(one_layer.disposable(&avc(&[&nal(8, 0)]))); // RASL_N
        assert!(!one_layer.disposable(&avc(&[&nal(1, 0)]))); // TRAIL_R
        assert!(!one_layer.disposable(&avc(&[&nal(19, 0)]))); // IDR_W_RADL
        // Two sub-layers: a TRAIL_N of sub-layer 0 may be referenced by sub-layer 1.
        let mut two = Bitstream { max_temporal_id: Some(1), ..one_layer.clone() };
        assert!(!two.disposable(&avc(&[&nal(0, 0)])));
        assert!(two.disposable(&avc(&[&nal(0, 1)])));
        // Unknown sub-layers: nothing is left out, until an in-band SPS says (one sub-layer).
        let mut unknown = Bitstream { codec: Codec::H265, length_size: None, max_temporal_id: None };
        assert!(!unknown.disposable(&annex_b(&[&nal(0, 0)])));
        let sps = [33 << 1, 1, 0x01, 0x01];
        assert!(unknown.disposable(&annex_b(&[&sps, &nal(0, 0)])));
        assert!(unknown.disposable(&annex_b(&[&nal(0, 0)])));
        // Another layer (nuh_layer_id 1) is kept.
        assert!(!one_layer.disposable(&avc(&[&[0x00, (1 << 3) | 1, 0xaf]])));
    }

    #[test]
    fn the_layout_comes_from_the_caps() {
        crate::video::init().unwrap();
        let avcc = gst::Buffer::from_slice([1u8, 0x64, 0, 0x1f, 0xff, 0xe1]);
        let caps = gst::Caps::builder("video/x-h264")
            .field("stream-format", "avc")
            .field("alignment", "au")
            .field("codec_data", avcc)
            .build();
        assert_eq!(Bitstream::from_caps(&caps), Some(h264(Some(4))));
        let nal =
            gst::Caps::builder("video/x-h264").field("stream-format", "byte-stream").field("alignment", "nal").build();
        assert_eq!(Bitstream::from_caps(&nal), None, "one NAL unit a buffer is not a picture");
        let mut hvcc = vec![0u8; 23];
        hvcc[21] = (1 << 3) | 3;
        let caps = gst::Caps::builder("video/x-h265")
            .field("stream-format", "hvc1")
            .field("alignment", "au")
            .field("codec_data", gst::Buffer::from_slice(hvcc))
            .build();
        assert_eq!(
            Bitstream::from_caps(&caps),
            Some(Bitstream { codec: Codec::H265, length_size: Some(4), max_temporal_id: Some(0) })
        );
        assert_eq!(Bitstream::from_caps(&gst::Caps::builder("video/x-vp9").build()), None);
    }
}
