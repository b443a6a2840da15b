//! The dashcam view of a generated drive, drawn straight into I420 planes.
//!
//! A pinhole camera `CAMERA_HEIGHT_M` above a flat three-lane road. What moves, and why:
//! - dashed lane markings (3 m dash, 9 m gap) sit at fixed road positions, so they flow towards
//!   the camera at the car's speed (the drawing takes the distance travelled);
//! - the road bends with the path's curvature (yaw rate over speed) and a mountain skyline
//!   scrolls with the heading (the integral of the yaw rate), so the view turns with the yaw;
//! - a lead car is a box 1.8 m wide and 1.4 m tall standing on the road at its distance, so its
//!   size on screen is inversely proportional to the distance;
//! - the top-left corner carries the drive's frame number as a row of black and white blocks
//!   (most significant bit first), like a dashcam's burned-in timestamp, so tests can tell
//!   which frame a decoder returned.
//!
//! A [`Scenery`] sets the colours, the dash and gap of the markings and the roadside posts; the
//! default is the plain highway every drive of the `highway` script shows, and
//! [`Scenery::drawn`] a seed-driven variety (the `varied` script).
//!
//! Everything is spans of flat colour (memset fills), which is what makes an hour of 720p render
//! and encode in minutes.

/// Camera height above the road, m.
pub const CAMERA_HEIGHT_M: f64 = 1.3;
/// Bits of the burned-in frame number.
pub const COUNTER_BITS: u32 = 20;

/// What one frame shows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    /// Distance travelled since the drive started, m.
    pub distance_m: f64,
    /// Heading since the drive started, rad (positive: turned right).
    pub heading_rad: f64,
    /// Speed, m/s.
    pub speed_ms: f64,
    /// Yaw rate, rad/s (positive: turning right).
    pub yaw_rate_rads: f64,
    /// Lead car distance, m.
    pub lead_m: Option<f64>,
    /// Frame number burned into the corner.
    pub counter: u32,
}

/// What a drive's road looks like.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenery {
    /// Grass, RGB.
    pub grass: [u8; 3],
    /// Road surface, RGB.
    pub road: [u8; 3],
    /// Mountains, RGB.
    pub mountain: [u8; 3],
    /// The lead car's body, RGB.
    pub car: [u8; 3],
    /// Length of a dash of the lane markings, m.
    pub dash_m: f64,
    /// Dash plus gap, m.
    pub period_m: f64,
    /// Roadside posts: `(mean spacing m, seed of their positions)`; `None`: no posts.
    pub posts: Option<(f64, u64)>,
    /// Phase of the skyline's ridges, rad.
    pub ridge_phase: f64,
}

impl Default for Scenery {
    fn default() -> Self {
        Self {
            grass: [70, 120, 50],
            road: [90, 90, 95],
            mountain: [95, 105, 125],
            car: [150, 25, 30],
            dash_m: 3.0,
            period_m: 12.0,
            posts: None,
            ridge_phase: 0.0,
        }
    }
}

impl Scenery {
    /// A scenery drawn from `rng`: colours around the default's (the lead car stays a saturated
    /// red, conspicuous on any road), markings of 2 to 6 m in
    /// periods of 9 to 20 m, posts every 12 to 40 m at irregular places (so that no two
    /// frames of a drive look alike), another skyline.
    pub fn drawn(rng: &mut super::Rng) -> Self {
        let mut jitter = |c: [u8; 3], by: f64| c.map(|x| (x as f64 + rng.range(-by, by)).clamp(0.0, 255.0) as u8);
        let (grass, road, mountain, car) = (
            jitter([70, 120, 50], 35.0),
            jitter([90, 90, 95], 30.0),
            jitter([95, 105, 125], 30.0),
            jitter([170, 30, 35], 35.0),
        );
        let dash_m = rng.range(2.0, 6.0);
        Self {
            grass,
            road,
            mountain,
            car,
            dash_m,
            period_m: dash_m + rng.range(6.0, 14.0),
            posts: Some((rng.range(12.0, 40.0), rng.next_u64())),
            ridge_phase: rng.range(0.0, std::f64::consts::TAU),
        }
    }

    /// Road positions (m from the drive's start) and sides (-1 left, 1 right) of the posts
    /// between `from` and `to` m.
    fn posts_between(&self, from: f64, to: f64) -> Vec<(f64, f64)> {
        let Some((spacing, seed)) = self.posts else { return Vec::new() };
        let first = (from / spacing).floor() as i64 - 1;
        let last = (to / spacing).ceil() as i64 + 1;
        let mut out = Vec::new();
        for k in first..=last {
            for side in [-1.0f64, 1.0] {
                let mut r = super::Rng::new(seed ^ (k as u64).wrapping_mul(0x9E37_79B9) ^ (side > 0.0) as u64);
                let at = (k as f64 + r.f64()) * spacing;
                if (from..to).contains(&at) {
                    out.push((at, side));
                }
            }
        }
        out
    }
}

/// Height of a roadside post, m.
const POST_M: f64 = 3.0;

#[derive(Debug, Clone, Copy, PartialEq)]
struct Yuv(u8, u8, u8);

const fn yuv(r: u8, g: u8, b: u8) -> Yuv {
    // BT.601, limited range (what GStreamer assumes for I420 at these sizes).
    let (r, g, b) = (r as i32, g as i32, b as i32);
    let y = ((66 * r + 129 * g + 25 * b + 128) >> 8) + 16;
    let u = ((-38 * r - 74 * g + 112 * b + 128) >> 8) + 128;
    let v = ((112 * r - 94 * g - 18 * b + 128) >> 8) + 128;
    Yuv(y as u8, u as u8, v as u8)
}

const LINE: Yuv = yuv(235, 235, 235);
const POST: Yuv = yuv(60, 45, 35);
const WINDOW: Yuv = yuv(35, 40, 50);
const LIGHT: Yuv = yuv(255, 40, 30);
const BLACK: Yuv = yuv(0, 0, 0);
const WHITE: Yuv = yuv(255, 255, 255);

/// Draws views of one size into I420 frames.
#[derive(Debug, Clone)]
pub struct Renderer {
    width: usize,
    height: usize,
    focal: f64,
    horizon: f64,
    skyline: Vec<usize>,
    spans: Vec<(usize, usize, u8)>,
    scenery: Scenery,
    palette: [Yuv; 9],
    /// This frame's posts on screen: (centre x, half width, top y, bottom y).
    posts: Vec<(f64, f64, f64, f64)>,
}

fn palette(s: &Scenery) -> [Yuv; 9] {
    let c = |x: [u8; 3]| yuv(x[0], x[1], x[2]);
    [c(s.grass), c(s.road), LINE, c(s.car), WINDOW, LIGHT, BLACK, WHITE, POST]
}

/// Half-open pixel span `[a, b)` of one colour on a row.
fn span(spans: &mut Vec<(usize, usize, u8)>, a: f64, b: f64, width: usize, colour: u8) {
    let a = a.round().clamp(0.0, width as f64) as usize;
    let b = b.round().clamp(0.0, width as f64) as usize;
    if b > a {
        spans.push((a, b, colour));
    }
}

impl Renderer {
    /// A renderer for `width` x `height` frames (both even).
    pub fn new(width: usize, height: usize) -> Self {
        assert!(
            width >= 16 && height >= 16 && width.is_multiple_of(2) && height.is_multiple_of(2),
            "frame size {width}x{height}"
        );
        Self {
            width,
            height,
            // About 90 degrees of horizontal field of view, like a dashcam's.
            focal: width as f64 * 0.5,
            horizon: height as f64 * 0.42,
            skyline: vec![0; width],
            spans: Vec::new(),
            scenery: Scenery::default(),
            palette: palette(&Scenery::default()),
            posts: Vec::new(),
        }
    }

    /// The same renderer drawing `scenery`.
    pub fn with_scenery(mut self, scenery: &Scenery) -> Self {
        self.palette = palette(scenery);
        self.scenery = scenery.clone();
        self
    }

    /// Bytes of one I420 frame.
    pub fn frame_bytes(&self) -> usize {
        self.width * self.height * 3 / 2
    }

    /// Screen offset of the road centre at distance `z` (the path's curvature bends it).
    fn bend(&self, v: &View, z: f64) -> f64 {
        let curvature = v.yaw_rate_rads / v.speed_ms.max(3.0);
        (0.5 * self.focal * curvature * z).clamp(-2.0 * self.width as f64, 2.0 * self.width as f64)
    }

    /// The colour spans of full-resolution row `y` (colour indices into `PALETTE`).
    fn row(&mut self, v: &View, y: usize) {
        let mut spans = std::mem::take(&mut self.spans);
        spans.clear();
        let (w, cx, f) = (self.width, self.width as f64 / 2.0, self.focal);
        let yc = y as f64 + 0.5;
        if yc <= self.horizon {
            // Sky with the skyline: drawn per pixel by `draw` (colour 255 marks it).
            spans.push((0, w, 255));
        } else {
            let z = f * CAMERA_HEIGHT_M / (yc - self.horizon);
            let x0 = cx + self.bend(v, z);
            let at = |x_m: f64| x0 + f * x_m / z;
            span(&mut spans, 0.0, at(-7.5), w, 0);
            span(&mut spans, at(-7.5), at(7.5), w, 1);
            span(&mut spans, at(7.5), w as f64, w, 0);
            // Solid edge lines, and dashed lines between the lanes. A line is at least a pixel.
            let min = 0.5 * z / f;
            for edge in [-5.5, 5.5] {
                span(&mut spans, at(edge - 0.075f64.max(min)), at(edge + 0.075f64.max(min)), w, 2);
            }
            if (z + v.distance_m).rem_euclid(self.scenery.period_m) < self.scenery.dash_m {
                for lane in [-1.8, 1.8] {
                    span(&mut spans, at(lane - 0.06f64.max(min)), at(lane + 0.06f64.max(min)), w, 2);
                }
            }
            // The lead car, a box on the road at its distance.
            if let Some(d) = v.lead_m.filter(|d| *d >= 2.0) {
                let bottom = self.horizon + f * CAMERA_HEIGHT_M / d;
                let top = bottom - f * 1.4 / d;
                if yc >= top && yc < bottom {
                    let xc = cx + self.bend(v, d);
                    let half = f * 0.9 / d;
                    let u = (yc - top) / (bottom - top);
                    span(&mut spans, xc - half, xc + half, w, 3);
                    if u < 0.4 {
                        span(&mut spans, xc - 0.8 * half, xc + 0.8 * half, w, 4);
                    } else if (0.5..0.65).contains(&u) {
                        span(&mut spans, xc - 0.95 * half, xc - 0.6 * half, w, 5);
                        span(&mut spans, xc + 0.6 * half, xc + 0.95 * half, w, 5);
                    }
                }
            }
        }
        // Roadside posts, over grass and sky alike.
        for &(xc, half, top, bottom) in &self.posts {
            if yc >= top && yc < bottom {
                span(&mut spans, xc - half, xc + half, w, 8);
            }
        }
        // The frame number: COUNTER_BITS blocks across the left half of the top rows.
        if y < (self.height / 24).max(2) {
            let bw = w / 2 / COUNTER_BITS as usize;
            for bit in 0..COUNTER_BITS {
                let on = v.counter >> (COUNTER_BITS - 1 - bit) & 1 == 1;
                let a = bit as usize * bw;
                spans.push((a, a + bw, if on { 7 } else { 6 }));
            }
        }
        self.spans = spans;
    }

    /// Draws `v` into `frame`, an I420 buffer of [`Self::frame_bytes`].
    pub fn draw(&mut self, v: &View, frame: &mut [u8]) {
        let (w, h) = (self.width, self.height);
        let mountain = yuv(self.scenery.mountain[0], self.scenery.mountain[1], self.scenery.mountain[2]);
        let mut posts = std::mem::take(&mut self.posts);
        posts.clear();
        for (at, side) in self.scenery.posts_between(v.distance_m + 3.0, v.distance_m + 150.0) {
            let z = at - v.distance_m;
            let (f, cx) = (self.focal, w as f64 / 2.0);
            let half = (f * 0.15 / z).max(0.5);
            let xc = cx + self.bend(v, z) + f * side * 8.5 / z;
            posts.push((
                xc,
                half,
                self.horizon - f * (POST_M - CAMERA_HEIGHT_M) / z,
                self.horizon + f * CAMERA_HEIGHT_M / z,
            ));
        }
        self.posts = posts;
        assert_eq!(frame.len(), self.frame_bytes(), "I420 frame size");
        let (luma, chroma) = frame.split_at_mut(w * h);
        let (u_plane, v_plane) = chroma.split_at_mut(w * h / 4);
        // The skyline: mountains whose height is a function of the compass direction.
        let f = self.focal;
        for (x, top) in self.skyline.iter_mut().enumerate() {
            let a = v.heading_rad + ((x as f64 + 0.5 - w as f64 / 2.0) / f).atan();
            let p = self.scenery.ridge_phase;
            let ridge = 0.5 + 0.3 * (3.0 * a + p).sin() + 0.2 * (11.0 * a + 2.0 + 2.0 * p).sin();
            *top = (self.horizon - h as f64 * (0.02 + 0.1 * ridge)).max(0.0) as usize;
        }
        let peak = self.skyline.iter().copied().min().unwrap_or(0);
        for y in 0..h {
            self.row(v, y);
            let row = &mut luma[y * w..(y + 1) * w];
            let chroma_row = y % 2 == 0;
            let (cu, cv) = if chroma_row {
                let c = y / 2 * (w / 2);
                (Some(&mut u_plane[c..c + w / 2]), Some(&mut v_plane[c..c + w / 2]))
            } else {
                (None, None)
            };
            let (mut cu, mut cv) = (cu, cv);
            for &(a, b, colour) in &self.spans {
                if colour == 255 {
                    // Sky: a gradient towards the horizon, mountains below the skyline.
                    let t = y as f64 / self.horizon.max(1.0);
                    let sky = yuv((110.0 + 80.0 * t) as u8, (150.0 + 60.0 * t) as u8, 235);
                    if y < peak {
                        row[a..b].fill(sky.0);
                        if let (Some(u), Some(vv)) = (cu.as_deref_mut(), cv.as_deref_mut()) {
                            u[a / 2..b.div_ceil(2).min(w / 2)].fill(sky.1);
                            vv[a / 2..b.div_ceil(2).min(w / 2)].fill(sky.2);
                        }
                        continue;
                    }
                    for x in a..b {
                        let c = if y >= self.skyline[x] { mountain } else { sky };
                        row[x] = c.0;
                        if x % 2 == 0
                            && let (Some(u), Some(vv)) = (cu.as_deref_mut(), cv.as_deref_mut())
                        {
                            u[x / 2] = c.1;
                            vv[x / 2] = c.2;
                        }
                    }
                    continue;
                }
                let c = self.palette[colour as usize];
                row[a..b].fill(c.0);
                if let (Some(u), Some(vv)) = (cu.as_deref_mut(), cv.as_deref_mut()) {
                    let (ca, cb) = (a / 2, b.div_ceil(2).min(w / 2));
                    u[ca..cb].fill(c.1);
                    vv[ca..cb].fill(c.2);
                }
            }
        }
    }

    /// Reads the burned-in frame number back from an RGB image of any size (`rgb` is
    /// `height * width * 3` bytes); `None` when the blocks are not clearly black or white.
    pub fn read_counter(rgb: &[u8], width: usize, height: usize) -> Option<u32> {
        let block_h = height as f64 / 24.0;
        let block_w = width as f64 / 2.0 / COUNTER_BITS as f64;
        let y = (block_h / 2.0) as usize;
        let mut n = 0u32;
        for bit in 0..COUNTER_BITS {
            let x = ((bit as f64 + 0.5) * block_w) as usize;
            let p = &rgb[(y * width + x) * 3..(y * width + x) * 3 + 3];
            let l = (p[0] as u32 + p[1] as u32 + p[2] as u32) / 3;
            n = n << 1
                | match l {
                    0..=70 => 0,
                    185.. => 1,
                    _ => return None,
                };
        }
        Some(n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn view() -> View {
        View { distance_m: 0.0, heading_rad: 0.0, speed_ms: 25.0, yaw_rate_rads: 0.0, lead_m: None, counter: 0 }
    }

    fn luma(r: &mut Renderer, v: &View) -> Vec<u8> {
        let mut f = vec![0; r.frame_bytes()];
        r.draw(v, &mut f);
        f.truncate(r.width * r.height);
        f
    }

    #[test]
    fn markings_flow_and_the_lead_car_grows_as_it_nears() {
        let mut r = Renderer::new(320, 180);
        let a = luma(&mut r, &view());
        // Moving one full dash period shows the same road; half a period does not.
        assert_eq!(a, luma(&mut r, &View { distance_m: 12.0, ..view() }));
        assert_ne!(a, luma(&mut r, &View { distance_m: 6.0, ..view() }));
        let car = |r: &mut Renderer, d| {
            let with = luma(r, &View { lead_m: Some(d), ..view() });
            with.iter().zip(&a).filter(|(x, y)| x != y).count()
        };
        let (far, near) = (car(&mut r, 40.0), car(&mut r, 10.0));
        // Area goes with 1 / distance squared: 16x, give or take the rounding of the edges.
        assert!(near > 12 * far && near < 20 * far, "far {far} near {near}");
    }

    #[test]
    fn turning_right_moves_the_skyline_left() {
        let mut r = Renderer::new(320, 180);
        let sky_top = |r: &mut Renderer, heading| {
            let _ = luma(r, &View { heading_rad: heading, ..view() });
            r.skyline.clone()
        };
        let a = sky_top(&mut r, 0.0);
        let b = sky_top(&mut r, 0.1);
        // 0.1 rad at a focal length of 160 px is 16 px near the centre.
        let shifted = (130..190).filter(|&x| a[x].abs_diff(b[x - 16]) <= 1).count();
        assert!(shifted > 55, "{shifted} of 60 columns moved left by 16 px");
    }

    #[test]
    fn posts_stand_at_fixed_road_places() {
        let scenery = Scenery { posts: Some((20.0, 7)), ..Scenery::default() };
        let mut plain = Renderer::new(320, 180);
        let mut r = Renderer::new(320, 180).with_scenery(&scenery);
        let at = |d| View { distance_m: d, ..view() };
        // Posts change the picture; and the same places are drawn again when the car comes by
        // again (nothing depends on the frame, only on the distance).
        assert_ne!(luma(&mut plain, &at(0.0)), luma(&mut r, &at(0.0)));
        assert_eq!(luma(&mut r, &at(37.0)), luma(&mut r.clone(), &at(37.0)));
        // One dash period further the markings repeat but the posts do not.
        assert_ne!(luma(&mut r, &at(0.0)), luma(&mut r, &at(12.0)));
        assert_eq!(luma(&mut plain, &at(0.0)), luma(&mut plain, &at(12.0)));
        let posts = scenery.posts_between(0.0, 400.0);
        assert!((30..=50).contains(&posts.len()), "{} posts in 400 m on two sides at 20 m", posts.len());
    }

    #[test]
    fn frame_number_reads_back() {
        let mut r = Renderer::new(640, 360);
        let mut f = vec![0; r.frame_bytes()];
        r.draw(&View { counter: 0xA5A5A, ..view() }, &mut f);
        // I420 to grey RGB is enough for black and white blocks.
        let rgb: Vec<u8> = f[..640 * 360].iter().flat_map(|&y| [y, y, y]).collect();
        let rgb: Vec<u8> = rgb.iter().map(|&y| ((y as i32 - 16) * 255 / 219).clamp(0, 255) as u8).collect();
        assert_eq!(Renderer::read_counter(&rgb, 640, 360), Some(0xA5A5A));
    }
}
