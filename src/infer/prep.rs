//! Turning frames into a model's input tensor: RGB bytes to normalised floats in the model's
//! layout and colour order, through one lookup table per channel (a frame is 196 608 bytes at
//! 256 x 256; a multiply, subtract and divide per byte would cost more than the copy).

use serde::Deserialize;

/// How a model wants its input laid out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, schemars::JsonSchema)]
pub enum Layout {
    /// Images, one per frame: `[N, C, H, W]`.
    #[serde(rename = "NCHW")]
    Nchw,
    /// Images, one per frame: `[N, H, W, C]`.
    #[serde(rename = "NHWC")]
    Nhwc,
    /// A vector per frame (latents): `[N, C]`.
    #[serde(rename = "NC")]
    Nc,
    /// A clip of vectors: `[B, T, C]`.
    #[serde(rename = "BTC")]
    Btc,
    /// A clip of images: `[B, T, C, H, W]`.
    #[serde(rename = "BTCHW")]
    Btchw,
    /// A clip of images: `[B, T, H, W, C]`.
    #[serde(rename = "BTHWC")]
    Bthwc,
}

impl Layout {
    /// Whether the model sees whole clips (`[B, T, ...]`) rather than single frames.
    pub fn is_sequence(self) -> bool {
        matches!(self, Layout::Btc | Layout::Btchw | Layout::Bthwc)
    }

    /// Whether it takes images (pixels) rather than vectors.
    pub fn is_image(self) -> bool {
        !matches!(self, Layout::Nc | Layout::Btc)
    }

    /// Whether channels come before rows and columns.
    pub fn planar(self) -> bool {
        matches!(self, Layout::Nchw | Layout::Btchw)
    }

    /// The tensor shape for `n` frames (or `b` clips of `t` frames) of items of `item` (an
    /// image's `[H, W, 3]`, or a vector's `[C]`).
    pub fn shape(self, n: usize, t: usize, item: &[usize]) -> Vec<usize> {
        let lead: Vec<usize> = if self.is_sequence() { vec![n, t] } else { vec![n] };
        let tail: Vec<usize> = match (self.is_image(), item) {
            (true, [h, w, c]) if self.planar() => vec![*c, *h, *w],
            _ => item.to_vec(),
        };
        lead.into_iter().chain(tail).collect()
    }

    /// The name as the YAML spells it.
    pub fn name(self) -> &'static str {
        match self {
            Layout::Nchw => "NCHW",
            Layout::Nhwc => "NHWC",
            Layout::Nc => "NC",
            Layout::Btc => "BTC",
            Layout::Btchw => "BTCHW",
            Layout::Bthwc => "BTHWC",
        }
    }
}

/// Colour order of the model's channels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum Color {
    /// Red, green, blue (what dashflow decodes).
    Rgb,
    /// Blue, green, red (OpenCV-trained models).
    Bgr,
}

/// RGB bytes to normalised floats: `(byte * scale - mean[c]) / std[c]` for the model's channel
/// `c`, in its colour order.
#[derive(Debug, Clone)]
pub struct Normalize {
    lut: [[f32; 256]; 3],
    /// Source channel of each model channel.
    order: [usize; 3],
}

impl Normalize {
    /// The table for a contract.
    pub fn new(color: Color, scale: f32, mean: [f32; 3], std: [f32; 3]) -> Self {
        let mut lut = [[0f32; 256]; 3];
        for (c, table) in lut.iter_mut().enumerate() {
            for (v, x) in table.iter_mut().enumerate() {
                *x = (v as f32 * scale - mean[c]) / std[c];
            }
        }
        let order = match color {
            Color::Rgb => [0, 1, 2],
            Color::Bgr => [2, 1, 0],
        };
        Self { lut, order }
    }

    /// Appends one RGB frame as `[3, H, W]`.
    pub fn planar(&self, rgb: &[u8], out: &mut Vec<f32>) {
        let px = rgb.len() / 3;
        let start = out.len();
        out.resize(start + rgb.len(), 0.0);
        let (r, rest) = out[start..].split_at_mut(px);
        let (g, b) = rest.split_at_mut(px);
        let [lr, lg, lb] = [&self.lut[0], &self.lut[1], &self.lut[2]];
        let [sr, sg, sb] = self.order;
        for (i, p) in rgb.chunks_exact(3).enumerate() {
            r[i] = lr[p[sr] as usize];
            g[i] = lg[p[sg] as usize];
            b[i] = lb[p[sb] as usize];
        }
    }

    /// Appends one RGB frame as `[H, W, 3]`.
    pub fn interleaved(&self, rgb: &[u8], out: &mut Vec<f32>) {
        out.reserve(rgb.len());
        for p in rgb.chunks_exact(3) {
            for (c, &src) in self.order.iter().enumerate() {
                out.push(self.lut[c][p[src] as usize]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn planar_and_interleaved_hold_the_same_normalised_values() {
        let n = Normalize::new(Color::Rgb, 1.0 / 255.0, [0.5, 0.25, 0.0], [0.5, 0.25, 1.0]);
        let rgb = [255u8, 0, 51, 0, 255, 102];
        let (mut p, mut i) = (Vec::new(), Vec::new());
        n.planar(&rgb, &mut p);
        n.interleaved(&rgb, &mut i);
        let want_i = [1.0, -1.0, 0.2, -1.0, 3.0, 0.4];
        for (a, b) in i.iter().zip(want_i) {
            assert!((a - b).abs() < 1e-6, "{i:?}");
        }
        // planar: all reds, then greens, then blues
        let want_p = [1.0, -1.0, -1.0, 3.0, 0.2, 0.4];
        for (a, b) in p.iter().zip(want_p) {
            assert!((a - b).abs() < 1e-6, "{p:?}");
        }
    }

    #[test]
    fn bgr_swaps_the_outer_channels() {
        let n = Normalize::new(Color::Bgr, 1.0, [0.0; 3], [1.0; 3]);
        let mut out = Vec::new();
        n.interleaved(&[1, 2, 3], &mut out);
        assert_eq!(out, vec![3.0, 2.0, 1.0]);
    }

    #[test]
    fn shapes_follow_the_layout() {
        assert_eq!(Layout::Nchw.shape(4, 0, &[256, 128, 3]), vec![4, 3, 256, 128]);
        assert_eq!(Layout::Nhwc.shape(4, 0, &[256, 128, 3]), vec![4, 256, 128, 3]);
        assert_eq!(Layout::Btc.shape(1, 200, &[512]), vec![1, 200, 512]);
        assert_eq!(Layout::Btchw.shape(1, 8, &[64, 64, 3]), vec![1, 8, 3, 64, 64]);
        assert!(Layout::Btc.is_sequence() && !Layout::Nc.is_sequence());
    }
}
