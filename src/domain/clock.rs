//! Finding a drive's camera-to-CAN clock offset from the data itself: motion seen in the frames
//! matched with motion reported on CAN.
//!
//! From each pair of consecutive frames (a small grey copy of each), two signals at the pair's
//! midpoint on the camera clock:
//! - *rotation*: the horizontal shift of the upper band of the image (scenery far away, whose
//!   shift under a turn does not depend on depth), from the cross-correlation of its column
//!   profiles, refined below a pixel; scenery moves left in a right turn, so minus the shift
//!   follows the CAN yaw rate;
//! - *change*: the mean absolute difference of the lower band (the road flowing past), which
//!   is zero at a standstill and grows with speed.
//!
//! For each candidate offset `o` (camera time = CAN time + `o`, over `+-search`), the normalised
//! cross-correlation of each signal with its CAN counterpart (yaw rate, speed) taken at
//! `midpoint - o`; the curves of the signals that move enough on CAN are averaged, the best
//! offset is refined below the grid step by a parabola through the peak, and the confidence is
//! the peak's height above the best peak at least a second away.

/// A frame's small grey copy: the upper band's column profile and the lower band's pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct Thumb {
    /// Column means of the upper band, `PROFILE` columns.
    pub profile: Vec<f32>,
    /// The lower band, `LOW_W x LOW_H` grey pixels.
    pub low: Vec<f32>,
}

/// Columns of a profile.
pub const PROFILE: usize = 128;
const LOW_W: usize = 64;
const LOW_H: usize = 24;
/// Largest shift searched between two frames, profile columns.
const MAX_SHIFT: usize = 24;

impl Thumb {
    /// The thumb of an RGB frame (`height * width * 3` bytes, row-major). The upper band is
    /// rows 10 % to 45 % (below a burned-in timestamp, above the road), the lower 60 % to 95 %.
    pub fn of(rgb: &[u8], width: usize, height: usize) -> Thumb {
        let grey = |x: usize, y: usize| {
            let p = &rgb[(y * width + x) * 3..(y * width + x) * 3 + 3];
            (p[0] as f32 * 0.299 + p[1] as f32 * 0.587 + p[2] as f32 * 0.114) / 255.0
        };
        let (top, bottom) = (height / 10, height * 45 / 100);
        let mut profile = vec![0f32; PROFILE];
        for (c, v) in profile.iter_mut().enumerate() {
            let (x0, x1) = (c * width / PROFILE, ((c + 1) * width / PROFILE).max(c * width / PROFILE + 1));
            let mut sum = 0.0;
            let mut n = 0;
            for y in (top..bottom.max(top + 1)).step_by(2) {
                for x in x0..x1.min(width) {
                    sum += grey(x, y);
                    n += 1;
                }
            }
            *v = sum / n.max(1) as f32;
        }
        let (y0, y1) = (height * 60 / 100, height * 95 / 100);
        let mut low = vec![0f32; LOW_W * LOW_H];
        for j in 0..LOW_H {
            let y = y0 + j * (y1 - y0) / LOW_H;
            for i in 0..LOW_W {
                low[j * LOW_W + i] = grey(i * width / LOW_W + width / LOW_W / 2, y.min(height - 1));
            }
        }
        Thumb { profile, low }
    }
}

/// The shift (profile columns, sub-column) that best maps `a` onto `b` (`b[x] ~ a[x - s]`),
/// and the correlation at it.
pub fn shift(a: &[f32], b: &[f32]) -> (f64, f64) {
    let n = a.len();
    let score = |s: isize| {
        // Zero-mean correlation over the overlap.
        let (lo, hi) = ((s.max(0)) as usize, (n as isize + s.min(0)) as usize);
        let m = hi - lo;
        if m < n / 2 {
            return f64::NEG_INFINITY;
        }
        let (mut sa, mut sb) = (0.0f64, 0.0f64);
        for x in lo..hi {
            sa += a[(x as isize - s) as usize] as f64;
            sb += b[x] as f64;
        }
        let (ma, mb) = (sa / m as f64, sb / m as f64);
        let (mut num, mut da, mut db) = (0.0, 0.0, 0.0);
        for x in lo..hi {
            let u = a[(x as isize - s) as usize] as f64 - ma;
            let v = b[x] as f64 - mb;
            num += u * v;
            da += u * u;
            db += v * v;
        }
        if da <= 1e-12 || db <= 1e-12 { 0.0 } else { num / (da * db).sqrt() }
    };
    let k = MAX_SHIFT as isize;
    let scores: Vec<f64> = (-k..=k).map(score).collect();
    let best = (0..scores.len()).max_by(|&i, &j| scores[i].total_cmp(&scores[j])).expect("scores");
    let s = best as f64 - k as f64;
    let refined = if best > 0 && best + 1 < scores.len() {
        s + parabola(scores[best - 1], scores[best], scores[best + 1])
    } else {
        s
    };
    (refined, scores[best])
}

/// The vertex offset (in steps, within +-0.5) of the parabola through three equally spaced
/// values around a maximum.
fn parabola(l: f64, c: f64, r: f64) -> f64 {
    let d = l - 2.0 * c + r;
    if d.abs() < 1e-12 || !d.is_finite() { 0.0 } else { (0.5 * (l - r) / d).clamp(-0.5, 0.5) }
}

/// The two video signals of a pair of frames, at its midpoint on the camera clock.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairSignal {
    /// Midpoint, camera clock, ns.
    pub t_ns: i64,
    /// Rotation: minus the upper band's shift, columns per second.
    pub rotation: f64,
    /// Change: mean absolute difference of the lower band, per second.
    pub change: f64,
}

/// The signals of two consecutive frames at camera times `ta < tb`.
pub fn pair(a: &Thumb, b: &Thumb, ta: i64, tb: i64) -> PairSignal {
    let dt = (tb - ta) as f64 / 1e9;
    let (s, _) = shift(&a.profile, &b.profile);
    let change = a.low.iter().zip(&b.low).map(|(x, y)| (x - y).abs() as f64).sum::<f64>() / a.low.len() as f64;
    PairSignal { t_ns: ta + (tb - ta) / 2, rotation: -s / dt, change: change / dt }
}

/// The video signals of a drive, from its frames as they stream past.
#[derive(Debug, Clone, Default)]
pub struct Motion {
    prev: Option<(Thumb, i64)>,
    /// The signals of each pair of consecutive frames.
    pub pairs: Vec<PairSignal>,
}

impl Motion {
    /// The next frame: `rgb` of `width x height`, at camera time `t_ns` (`None`: unknown, which
    /// breaks the pair). Frames further apart than `max_dt_ns` (a gap) make no pair.
    pub fn push(&mut self, rgb: &[u8], width: usize, height: usize, t_ns: Option<i64>, max_dt_ns: i64) {
        let Some(t) = t_ns else {
            self.prev = None;
            return;
        };
        let thumb = Thumb::of(rgb, width, height);
        if let Some((p, pt)) = &self.prev
            && t > *pt
            && t - pt <= max_dt_ns
        {
            self.pairs.push(pair(p, &thumb, *pt, t));
        }
        self.prev = Some((thumb, t));
    }
}

/// A CAN signal on a regular grid (NaN where unknown), for fast lookups at any instant.
#[derive(Debug, Clone)]
pub struct Grid {
    /// Time of the first value, ns.
    pub start_ns: i64,
    /// Spacing, ns.
    pub step_ns: i64,
    /// Values.
    pub v: Vec<f64>,
}

impl Grid {
    /// Samples `f` every `step_ns` from `start_ns` to `end_ns`.
    pub fn sample(start_ns: i64, end_ns: i64, step_ns: i64, f: impl Fn(i64) -> Option<f64>) -> Grid {
        let n = ((end_ns - start_ns) / step_ns).max(0) as usize + 1;
        let v = (0..n).map(|i| f(start_ns + i as i64 * step_ns).unwrap_or(f64::NAN)).collect();
        Grid { start_ns, step_ns, v }
    }

    /// Linear between grid points; NaN outside or next to an unknown point.
    pub fn at(&self, t_ns: i64) -> f64 {
        let x = (t_ns - self.start_ns) as f64 / self.step_ns as f64;
        if x < 0.0 || x > (self.v.len() - 1) as f64 {
            return f64::NAN;
        }
        let i = (x as usize).min(self.v.len().saturating_sub(2));
        let u = x - i as f64;
        match self.v.get(i + 1) {
            Some(b) => self.v[i] + (b - self.v[i]) * u,
            None => self.v[i],
        }
    }

    fn std(&self) -> f64 {
        let ok: Vec<f64> = self.v.iter().copied().filter(|x| x.is_finite()).collect();
        if ok.len() < 2 {
            return 0.0;
        }
        let m = ok.iter().sum::<f64>() / ok.len() as f64;
        (ok.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / ok.len() as f64).sqrt()
    }
}

/// How to search.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Search {
    /// Offsets searched: `-range_ns ..= range_ns` around `center_ns`.
    pub range_ns: i64,
    /// Centre of the search (the configured offset, or 0).
    pub center_ns: i64,
    /// Grid step of the search, ns.
    pub step_ns: i64,
    /// An estimate below this confidence is not used.
    pub min_confidence: f64,
}

impl Default for Search {
    fn default() -> Self {
        Self { range_ns: 10_000_000_000, center_ns: 0, step_ns: 20_000_000, min_confidence: 0.2 }
    }
}

/// What the search found.
#[derive(Debug, Clone, PartialEq)]
pub struct Estimate {
    /// The best offset (camera minus CAN), ns, if any signal could be matched.
    pub offset_ns: Option<i64>,
    /// The peak's correlation.
    pub peak: f64,
    /// The peak's height above the best other peak at least a second away (0 when nothing matched).
    pub confidence: f64,
    /// The signals matched (`yaw_rate`, `speed`).
    pub signals: Vec<&'static str>,
    /// Seconds of the drive with motion to match (yaw rate beyond 1 deg/s or acceleration
    /// beyond 0.5 m/s^2), on CAN.
    pub motion_s: f64,
}

impl Estimate {
    /// Whether the estimate can be used.
    pub fn confident(&self, s: &Search) -> bool {
        self.offset_ns.is_some() && self.confidence >= s.min_confidence
    }
}

/// Normalised cross-correlation of `a` with `b`, over the pairs where both are known.
fn ncc(a: &[f64], b: &[f64]) -> Option<f64> {
    let pairs: Vec<(f64, f64)> =
        a.iter().zip(b).filter(|(x, y)| x.is_finite() && y.is_finite()).map(|(x, y)| (*x, *y)).collect();
    if pairs.len() < 20 {
        return None;
    }
    let n = pairs.len() as f64;
    let (ma, mb) = (pairs.iter().map(|p| p.0).sum::<f64>() / n, pairs.iter().map(|p| p.1).sum::<f64>() / n);
    let (mut num, mut da, mut db) = (0.0, 0.0, 0.0);
    for (x, y) in &pairs {
        num += (x - ma) * (y - mb);
        da += (x - ma) * (x - ma);
        db += (y - mb) * (y - mb);
    }
    (da > 1e-12 && db > 1e-12).then(|| num / (da * db).sqrt())
}

/// Searches the offset that best matches the video `pairs` with CAN `yaw` (deg/s) and `speed`
/// (km/h).
// long: the search's steps (motion worth matching, the coarse scan, the refinement, the runner-up
// peak, the confidence) share the scan's curve; each step is commented where it starts.
pub fn estimate(pairs: &[PairSignal], yaw: &Grid, speed: &Grid, s: &Search) -> Estimate {
    // Motion on CAN worth matching.
    let mut motion = 0usize;
    for i in 1..yaw.v.len().min(speed.v.len()) {
        let acc = (speed.v[i] - speed.v[i - 1]) / 3.6 / (speed.step_ns as f64 / 1e9);
        if yaw.v[i].abs() >= 1.0 || acc.abs() >= 0.5 {
            motion += 1;
        }
    }
    let motion_s = motion as f64 * yaw.step_ns as f64 / 1e9;
    // Rotation against yaw rate is the precise match (a turn is seen the instant it happens,
    // whatever the depth); the road's change against speed is not (dashed markings alias at a
    // few frames per second), so it is used only where the drive never turns, and only for
    // its standstill-to-moving transitions: speed saturated at 15 km/h.
    let mut signals: Vec<(&'static str, Vec<f64>, Grid)> = Vec::new();
    if yaw.std() >= 1.0 {
        signals.push(("yaw_rate", pairs.iter().map(|p| p.rotation).collect(), yaw.clone()));
    } else {
        // Moving or not, on both sides: the video counts as moving where the road changes
        // clearly more than it does at its stillest. A stop's two edges are then matched with
        // the same bias, which cancels.
        let moving = Grid {
            v: speed.v.iter().map(|v| if v.is_nan() { f64::NAN } else { f64::from(*v > 1.0) }).collect(),
            ..speed.clone()
        };
        if moving.std() >= 0.05 {
            let mut sorted: Vec<f64> = pairs.iter().map(|p| p.change).filter(|c| c.is_finite()).collect();
            sorted.sort_by(f64::total_cmp);
            let (lo, mid) =
                (sorted.first().copied().unwrap_or(0.0), sorted.get(sorted.len() / 2).copied().unwrap_or(0.0));
            let threshold = lo + 0.15 * (mid - lo);
            signals.push(("speed", pairs.iter().map(|p| f64::from(p.change > threshold)).collect(), moving));
        }
    }
    let none = Estimate { offset_ns: None, peak: 0.0, confidence: 0.0, signals: Vec::new(), motion_s };
    if signals.is_empty() || pairs.len() < 20 {
        return none;
    }
    let steps = s.range_ns / s.step_ns;
    let offsets: Vec<i64> = (-steps..=steps).map(|k| s.center_ns + k * s.step_ns).collect();
    let curve: Vec<f64> = offsets
        .iter()
        .map(|&o| {
            let scores: Vec<f64> = signals
                .iter()
                .filter_map(|(_, video, grid)| {
                    let can: Vec<f64> = pairs.iter().map(|p| grid.at(p.t_ns - o)).collect();
                    ncc(video, &can)
                })
                .collect();
            if scores.len() == signals.len() { scores.iter().sum::<f64>() / scores.len() as f64 } else { f64::NAN }
        })
        .collect();
    let best = (0..curve.len()).filter(|&i| curve[i].is_finite()).max_by(|&i, &j| curve[i].total_cmp(&curve[j]));
    let Some(best) = best else { return none };
    let peak = curve[best];
    let refine = if best > 0 && best + 1 < curve.len() && curve[best - 1].is_finite() && curve[best + 1].is_finite() {
        parabola(curve[best - 1], peak, curve[best + 1])
    } else {
        0.0
    };
    let offset = offsets[best] + (refine * s.step_ns as f64).round() as i64;
    // The best other peak: a local maximum at least a second from this one (another turn
    // that fits nearly as well).
    // Found on the curve smoothed over half a second, so the ripples of a broad peak (a stop
    // matched by its edges) do not count as peaks of their own.
    let away = (1_000_000_000 / s.step_ns) as usize;
    let half = (250_000_000 / s.step_ns) as usize;
    let smooth: Vec<f64> = (0..curve.len())
        .map(|i| {
            let w: Vec<f64> = curve[i.saturating_sub(half)..(i + half + 1).min(curve.len())]
                .iter()
                .copied()
                .filter(|v| v.is_finite())
                .collect();
            if w.is_empty() { f64::NAN } else { w.iter().sum::<f64>() / w.len() as f64 }
        })
        .collect();
    let second = (1..smooth.len().saturating_sub(1))
        .filter(|&i| i.abs_diff(best) >= away && smooth[i] >= smooth[i - 1] && smooth[i] >= smooth[i + 1])
        .map(|i| smooth[i])
        .filter(|v| v.is_finite())
        .fold(f64::NEG_INFINITY, f64::max);
    let confidence = if second.is_finite() { peak - second } else { peak };
    Estimate { offset_ns: Some(offset), peak, confidence, signals: signals.iter().map(|s| s.0).collect(), motion_s }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_shifted_profile_is_found_below_a_column() {
        let a: Vec<f32> = (0..PROFILE).map(|x| ((x as f32) * 0.3).sin() + ((x as f32) * 0.071).cos()).collect();
        // b[x] = a[x - 3.5], by linear interpolation.
        let b: Vec<f32> = (0..PROFILE)
            .map(|x| {
                let u = x as f32 - 3.5;
                let i = u.floor().clamp(0.0, (PROFILE - 2) as f32) as usize;
                let f = u - i as f32;
                a[i] * (1.0 - f) + a[i + 1] * f
            })
            .collect();
        let (s, score) = shift(&a, &b);
        assert!((s - 3.5).abs() < 0.2, "{s}");
        assert!(score > 0.99);
    }

    #[test]
    fn the_offset_of_a_shifted_signal_is_found_with_confidence() {
        // Yaw: turns of a few seconds; the video sees it 1.23 s later on its clock.
        let yaw = |t: f64| 15.0 * (-(t - 20.0).powi(2) / 8.0).exp() - 12.0 * (-(t - 45.0).powi(2) / 4.0).exp();
        let offset_s = 1.23;
        let pairs: Vec<PairSignal> = (0..300)
            .map(|k| {
                let t = k as f64 * 0.2 + 0.1;
                PairSignal { t_ns: (t * 1e9) as i64, rotation: 0.7 * yaw(t - offset_s), change: 1.0 }
            })
            .collect();
        let g = Grid::sample(-20_000_000_000, 80_000_000_000, 10_000_000, |t| Some(yaw(t as f64 / 1e9)));
        let flat = Grid::sample(-20_000_000_000, 80_000_000_000, 10_000_000, |_| Some(50.0));
        let e = estimate(&pairs, &g, &flat, &Search::default());
        assert_eq!(e.signals, vec!["yaw_rate"]);
        let err = (e.offset_ns.unwrap() - 1_230_000_000).abs();
        assert!(err < 20_000_000, "{e:?}");
        assert!(e.confident(&Search::default()), "{e:?}");
        // Nothing moves: no estimate.
        let none = estimate(&pairs, &flat, &flat, &Search::default());
        assert_eq!(none.offset_ns, None);
        assert!(!none.confident(&Search::default()));
    }
}
