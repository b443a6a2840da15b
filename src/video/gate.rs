//! Which decoded frames the output needs, and which compressed pictures it can do without.
//!
//! The probes of a segment's pipeline share a [`Gate`]. Before the decoder, [`unshown`] tells
//! which pictures no output time falls on (those no other picture references are left out;
//! the others are decoded and marked `DECODE_ONLY`); after it, [`gate_drops`] drops the
//! decoded frames no output time falls on before they are scaled, and tracks damage. The gate
//! passes over the pictures the decoder did not push as over frames it drops, so what reaches
//! the scaler is exactly what it is when every picture is decoded and pushed.

use std::collections::VecDeque;

use super::Skipped;

/// State shared with the pad probes of a segment's pipeline.
#[derive(Debug, Default)]
pub(super) struct Gate {
    /// The output grid's origin (the first frame's pts) and the next output index.
    pub(super) first: Option<u64>,
    pub(super) next: u64,
    /// The previous decoded frame's pts.
    pub(super) prev: Option<u64>,
    /// The frames' stated durations are shorter than the time to the next frame (a variable
    /// frame rate stream with a bogus nominal rate): no frame is dropped by its duration.
    pub(super) untrusted_durations: bool,
    /// Decoder errors seen, and whether the frames are damaged (since an error, until a key
    /// frame decodes without one).
    pub(super) seen_errors: u64,
    pub(super) damaged: bool,
    /// The pts of damaged frames passed on, in order.
    pub(super) damaged_pts: VecDeque<u64>,
    /// The shortest time between two decoded pictures so far (ns): the source frame period.
    pub(super) period: Option<u64>,
    /// (pts, the source frame period as of that frame) of the frames passed on, in order: what
    /// a row showing the frame is measured against to be `frozen` (the same wherever the
    /// pipeline started, and however far ahead of the reader it decodes).
    pub(super) periods: VecDeque<(u64, u64)>,
    /// The pts of the key frames going into the decoder.
    pub(super) keys: VecDeque<u64>,
    /// A salvaged file's frame period (ns): its frames are fed in decode order, and decoders
    /// put them out in presentation order, so the n-th frame out is given time `n * period`.
    pub(super) retime: Option<u64>,
    /// Decoded frames seen by the probe.
    pub(super) seen: u64,
    /// Added to the frames' pts since a backward jump of the timestamps (ns).
    pub(super) offset: i64,
    /// Backward jumps: (the last frame's pts before, the pts it jumped to), ns.
    pub(super) back_jumps: Vec<(u64, u64)>,
    /// Pictures no output needs that the decoder did not push: left out before it (no other
    /// picture references them) or decoded and marked `DECODE_ONLY` (reference pictures).
    /// (pts, duration) by pts; the gate passes over each as over a frame it drops, so its
    /// decisions on the others are those it makes when every picture is decoded.
    pub(super) skipped: VecDeque<(u64, u64)>,
    /// (pts, duration) of the pictures given to the decoder since the gate's latest frame, by
    /// pts: the window [`unshown`] reads.
    pub(super) inputs: VecDeque<(u64, u64)>,
    /// Some frame so far did not last exactly until the next one (its stated duration).
    pub(super) irregular: bool,
    /// The first output index after the segment's chunk (the next chunk's first), when it
    /// decodes one: the pictures past it that the chunk's decoder still sees (its stop is half
    /// a second further, for the reordering) fill output times the next chunk emits and judges.
    pub(super) end: Option<u64>,
    /// Pictures left out before decoding, reference pictures marked `DECODE_ONLY`, and
    /// pictures not pushed that the output needed (0, unless [`unshown`] is wrong).
    pub(super) counts: Skipped,
}

/// A backward jump of the timestamps (a camera clock reset inside a file, a PTS wrap the
/// demuxer did not unwrap): a frame more than a second before the previous one. The frames
/// from there on continue one frame after the previous one (an offset kept for the rest of
/// the segment), so none is dropped as too early and `pts_ns` stays monotonic; the jump is
/// recorded. Returns the frame's pts to use.
pub(super) fn rebase(g: &mut Gate, raw: u64, duration: Option<u64>) -> u64 {
    let pts = (raw as i64).saturating_add(g.offset).max(0) as u64;
    match g.prev {
        Some(prev) if pts + 1_000_000_000 < prev => {
            let next = prev + duration.filter(|&d| d > 0).unwrap_or(1_000_000_000 / 30);
            g.offset += next as i64 - pts as i64;
            g.back_jumps.push((prev, pts));
            next
        }
        _ => pts,
    }
}

/// The pre-scaler probe's decision for a decoded frame at `pts` lasting `duration` (ns): true
/// drops it, because no output time falls within it. A frame is kept when an output time lies
/// within `[pts, pts + duration)`, which on a constant frame rate is exactly "the latest frame
/// at or before"; a frame without a duration is always kept, and so is every frame once the
/// durations proved shorter than the time between frames (a variable frame rate stream whose
/// nominal rate, such as 1000/1, is far above its real one). It also tracks the damage:
/// `errors` is the decoder's error count, and a frame decoded after a new error, and every one
/// after it until a key frame decodes cleanly, is recorded in `damaged_pts`. The pictures the
/// decoder did not push that come before `pts` are passed over first ([`Gate::skipped`]).
pub(super) fn gate_drops(g: &mut Gate, pts: u64, duration: Option<u64>, errors: u64, fps: (u64, u64)) -> bool {
    while let Some(&(s, d)) = g.skipped.front() {
        if s >= pts {
            // The frame itself: a decoder that pushed a picture marked `DECODE_ONLY`.
            if s == pts {
                g.skipped.pop_front();
            }
            break;
        }
        g.skipped.pop_front();
        // Not after the frames the gate has seen (out of order): nothing to pass over.
        if g.prev.is_some_and(|p| s <= p) {
            continue;
        }
        // The picture after it in presentation order, which the output shows from its time on.
        let next = g.skipped.front().map_or(pts, |&(n, _)| n.min(pts));
        if !step(g, s, Some(d), errors, fps) && shows(g, s, next, fps) {
            // Counted once, by the chunk that emits the output time (a chunk's decoder sees
            // pictures past its end, whose output times the next chunk emits).
            let first = g.first.unwrap_or(0);
            let index = first_at_or_after(s.saturating_sub(first) as u128, fps);
            if g.end.is_none_or(|end| index < end) {
                g.counts.misjudged += 1;
                tracing::warn!(
                    pts_ns = s,
                    output = index,
                    "a picture kept from the decoder was needed by an output time"
                );
            } else {
                tracing::debug!(
                    pts_ns = s,
                    output = index,
                    "past the chunk's end: the next chunk emits the output time"
                );
            }
        }
    }
    let drops = step(g, pts, duration, errors, fps);
    if !drops && g.damaged {
        g.damaged_pts.push_back(pts);
    }
    if !drops && let Some(p) = g.period {
        g.periods.push_back((pts, p));
    }
    drops
}

/// One frame through the gate: key frames and damage, the durations' trust, and whether an
/// output time falls within the frame (see [`gate_drops`]). True: no output time does.
fn step(g: &mut Gate, pts: u64, duration: Option<u64>, errors: u64, (fps_num, fps_den): (u64, u64)) -> bool {
    while g.keys.front().is_some_and(|&k| k < pts) {
        g.keys.pop_front();
    }
    let key = g.keys.front() == Some(&pts);
    if errors > g.seen_errors {
        g.seen_errors = errors;
        g.damaged = true;
    } else if key {
        g.damaged = false;
    }
    if let (Some(prev), Some(d)) = (g.prev, duration) {
        let delta = pts.saturating_sub(prev);
        // Not across a jump of the timestamps (a second or more), which is handled on its own.
        if delta > d + d / 2 && delta < 1_000_000_000 {
            g.untrusted_durations = true;
        }
        g.irregular |= delta.abs_diff(d) > TOLERANCE;
    }
    if let Some(prev) = g.prev
        && pts > prev
    {
        g.period = Some(g.period.map_or(pts - prev, |p| p.min(pts - prev)));
    }
    g.prev = Some(pts);
    let first = *g.first.get_or_insert(pts);
    if let Some(d) = duration.filter(|_| !g.untrusted_durations) {
        let end = (pts.saturating_sub(first) + d) as u128;
        if out_time(g.next, (fps_num, fps_den)) >= end && pts != first {
            return true;
        }
        while out_time(g.next, (fps_num, fps_den)) < end {
            g.next += 1;
        }
    }
    false
}

/// Whether an output time falls in `[from, to)` (pts, ns; `to` exclusive).
fn shows(g: &Gate, from: u64, to: u64, fps: (u64, u64)) -> bool {
    let first = g.first.unwrap_or(0);
    let (from, to) = (from.saturating_sub(first) as u128, to.saturating_sub(first) as u128);
    from < to && out_time(first_at_or_after(from, fps), fps) < to
}

/// The first output index whose time is at or after `t` (ns after the first frame).
fn first_at_or_after(t: u128, (fps_num, fps_den): (u64, u64)) -> u64 {
    (t * fps_num as u128).div_ceil(fps_den as u128 * 1_000_000_000) as u64
}

/// Rounding of timestamps to nanoseconds (a 29.97 fps stream's frames are 33 366 666.67 ns
/// apart): differences within this are none.
const TOLERANCE: u64 = 1_000;

/// Output time `k` (ns after the first frame) at `fps` (numerator, denominator).
fn out_time(k: u64, (fps_num, fps_den): (u64, u64)) -> u128 {
    k as u128 * 1_000_000_000 * fps_den as u128 / fps_num as u128
}

/// Before the decoder: records a picture at `pts` lasting `duration` (ns) going in, and says
/// whether no output time falls on it, so that the decoder need not push it (or, if no picture
/// references it, see it). While every frame the gate has seen lasted exactly until the next,
/// that is when no output time falls within `[pts, pts + duration)`; otherwise only when the
/// gate would drop it for certain: the pictures between the gate's latest frame and this one
/// have all gone in, with no gap that would make the gate distrust the durations, and no
/// output time falls between the end of the picture before it and its own end. Never for the
/// first frame, without a stated duration, once the durations proved untrue, after a backward
/// jump of the timestamps, or on a salvaged file (whose frames are timed by their count).
pub(super) fn unshown(g: &mut Gate, pts: u64, duration: Option<u64>, fps: (u64, u64)) -> bool {
    let Some(d) = duration.filter(|&d| d > 0) else { return false };
    let at = g.inputs.partition_point(|&(p, _)| p < pts);
    if g.inputs.get(at).is_some_and(|&(p, _)| p == pts) {
        return false;
    }
    g.inputs.insert(at, (pts, d));
    // The window starts at the last picture at or before the gate's latest frame.
    if let Some(prev) = g.prev {
        let keep = g.inputs.partition_point(|&(p, _)| p <= prev).saturating_sub(1);
        g.inputs.drain(..keep);
    }
    if g.inputs.len() > 1024 {
        g.inputs.pop_front();
    }
    if g.retime.is_some() || g.offset != 0 || g.untrusted_durations {
        return false;
    }
    let Some(first) = g.first.filter(|&f| pts > f) else { return false };
    // Every frame so far lasted exactly until the next (a constant frame rate, or a variable
    // one with true durations): the one before ends at `pts` (within the rounding of
    // timestamps), and the gate drops this one unless an output time falls from there to its end.
    if !g.irregular && g.prev.is_some() {
        return !shows(g, pts.saturating_sub(TOLERANCE).max(first), pts + d, fps);
    }
    // Otherwise the pictures between the gate's latest frame and this one must all have gone
    // in, with no gap the gate would take for durations shorter than the time between frames
    // (or a jump); then the gate drops this one unless an output time falls between the end of
    // the picture before it and its own end.
    let start = g.prev.unwrap_or(first);
    let from = g.inputs.partition_point(|&(p, _)| p < start);
    let at = g.inputs.partition_point(|&(p, _)| p < pts);
    if from >= at || g.inputs[from].0 != start {
        return false;
    }
    let gapless =
        g.inputs.range(from..=at).zip(g.inputs.range(from + 1..=at)).all(|(&(a, _), &(b, db))| b - a <= db + db / 2);
    let (q, dq) = g.inputs[at - 1];
    gapless && !shows(g, (q + dq).max(first), pts + d, fps)
}

/// Records a picture [`unshown`] found no output needs, which the decoder will not push.
pub(super) fn skip_picture(g: &mut Gate, pts: u64, duration: u64, left_out: bool) {
    let at = g.skipped.partition_point(|&(p, _)| p < pts);
    g.skipped.insert(at, (pts, duration));
    if left_out {
        g.counts.left_out += 1;
    } else {
        g.counts.decode_only += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A picture kept from the decoder that an output time falls on counts as misjudged in the
    /// chunk that emits that output time, and not in the chunk before it, whose decoder sees it
    /// only because its stop lies past its end.
    #[test]
    fn a_misjudged_picture_counts_only_in_the_chunk_that_emits_it() {
        for (end, counted) in [(None, 1), (Some(7), 1), (Some(6), 0)] {
            let mut g = Gate { end, ..Gate::default() };
            let d = 100 * MS / 3;
            for i in 0..36u64 {
                gate_drops(&mut g, i * d, Some(d), 0, (5, 1));
            }
            // Frame 36 (output 6, at 1.2 s) was kept from the decoder, wrongly: the gate sees
            // frame 37 after frame 35.
            skip_picture(&mut g, 36 * d, d, true);
            gate_drops(&mut g, 37 * d, Some(d), 0, (5, 1));
            assert_eq!(g.counts.misjudged, counted, "chunk end {end:?}");
        }
    }

    const MS: u64 = 1_000_000;

    /// Frames of 30 fps at 5 fps out: one in six kept, by their stated durations.
    #[test]
    fn the_gate_keeps_the_frame_each_output_time_falls_on() {
        let mut g = Gate::default();
        let kept: Vec<u64> =
            (0..30u64).filter(|&i| !gate_drops(&mut g, i * 100 * MS / 3, Some(100 * MS / 3), 0, (5, 1))).collect();
        assert_eq!(kept, vec![0, 6, 12, 18, 24]);
        assert!(!g.untrusted_durations);
    }

    /// Durations of 1 ms on frames 33 ms apart (a bogus nominal rate of 1000/1): after the
    /// second frame shows it, every frame is kept, so the latest one is there at each output
    /// time. A jump of the timestamps (a second or more) does not count.
    #[test]
    fn durations_shorter_than_the_time_between_frames_keep_every_frame() {
        let mut g = Gate::default();
        let dropped = (0..30u64).filter(|&i| gate_drops(&mut g, i * 33 * MS, Some(MS), 0, (5, 1))).count();
        assert_eq!(dropped, 0);
        assert!(g.untrusted_durations);
        let mut g = Gate::default();
        for (i, pts) in [0, 200 * MS, 3_600_000 * MS].into_iter().enumerate() {
            gate_drops(&mut g, pts, Some(200 * MS), 0, (5, 1));
            assert!(!g.untrusted_durations, "frame {i}");
        }
    }

    /// A clock reset inside a file (the timestamps go back an hour): the frames after it go on
    /// one frame after the last one, in order, and the jump is recorded.
    #[test]
    fn a_backward_jump_continues_after_the_last_frame() {
        let mut g = Gate::default();
        let hour = 3_600_000 * MS;
        let raw: Vec<u64> = (0..10u64).map(|i| i * 40 * MS + hour).chain((0..10u64).map(|i| i * 40 * MS)).collect();
        let mut out = Vec::new();
        for &r in &raw {
            let p = rebase(&mut g, r, Some(40 * MS));
            gate_drops(&mut g, p, Some(40 * MS), 0, (25, 1));
            out.push(p);
        }
        let want: Vec<u64> = (0..20u64).map(|i| i * 40 * MS + hour).collect();
        assert_eq!(out, want);
        assert_eq!(g.back_jumps, vec![(hour + 9 * 40 * MS, 0)]);
    }

    /// A frame decoded after a new decoder error is damaged, and so is every one after it
    /// until a key frame decodes without a new error.
    #[test]
    fn damage_lasts_from_an_error_to_the_next_clean_key_frame() {
        let mut g = Gate { keys: VecDeque::from([0, 10 * 40 * MS]), ..Gate::default() };
        let errors = |i: u64| if i >= 3 { 5 } else { 0 };
        for i in 0..15u64 {
            gate_drops(&mut g, i * 40 * MS, None, errors(i), (25, 1));
        }
        let damaged: Vec<u64> = g.damaged_pts.iter().map(|p| p / (40 * MS)).collect();
        assert_eq!(damaged, vec![3, 4, 5, 6, 7, 8, 9]);
    }

    /// A decoder fed `order` (indices of pictures `period` ns apart, in decode order, those of
    /// `disposable` referencing none) that puts a picture out once `delay` later ones went in,
    /// in presentation order, through the gate; with `skip`, the pictures [`unshown`] picks are
    /// kept from it. The frame shown at each output time (the latest passed to the scaler at or
    /// before it), and the gate.
    fn through(order: &[u64], period: u64, fps: (u64, u64), delay: usize, skip: bool) -> (Vec<u64>, Gate) {
        let mut g = Gate::default();
        let (mut held, mut passed) = (Vec::new(), Vec::new());
        let out = |g: &mut Gate, i: u64, passed: &mut Vec<u64>| {
            if !gate_drops(g, i * period, Some(period), 0, fps) {
                passed.push(i);
            }
        };
        for (n, &i) in order.iter().enumerate() {
            if skip && n > 0 && unshown(&mut g, i * period, Some(period), fps) {
                skip_picture(&mut g, i * period, period, i % 2 == 1);
            } else {
                held.push(i);
            }
            held.sort_unstable();
            while held.len() > delay {
                let i = held.remove(0);
                out(&mut g, i, &mut passed);
            }
        }
        for i in std::mem::take(&mut held) {
            out(&mut g, i, &mut passed);
        }
        let last = passed.last().copied().unwrap_or(0) * period;
        let shown = (0..).map(|k| out_time(k, fps) as u64).take_while(|&t| t <= last);
        (shown.map(|t| *passed.iter().rfind(|&&i| i * period <= t).unwrap()).collect(), g)
    }

    /// B-frames with a pyramid (decode order I0 P4 B2 b1 b3 ...), 30 fps to 5 fps: the frames
    /// the gate passes on are the same whether unshown pictures reach it or not, and most of
    /// them do not.
    #[test]
    fn pictures_kept_from_the_decoder_change_nothing_the_gate_passes() {
        let mut order = vec![0];
        for g in 0..30u64 {
            let b = 4 * g;
            order.extend([b + 4, b + 2, b + 1, b + 3]);
        }
        // A decoder puts pictures out in presentation order: at least 2 behind here.
        for delay in [2, 3, 6] {
            let (all, _) = through(&order, 100 * MS / 3, (5, 1), delay, false);
            let (some, g) = through(&order, 100 * MS / 3, (5, 1), delay, true);
            assert_eq!(all, some, "delay {delay}");
            assert_eq!(all, (0..20).map(|k| 6 * k).collect::<Vec<_>>());
            let c = g.counts;
            assert_eq!(c.misjudged, 0);
            assert!(c.left_out + c.decode_only >= 90, "{c:?}");
        }
    }

    /// A gap in the timestamps (frames missing) makes the stream irregular: pictures are kept
    /// from the decoder only where the gate would drop them for certain, and the frames shown
    /// stay the same.
    #[test]
    fn after_a_gap_only_pictures_the_gate_drops_for_certain_are_kept_from_it() {
        // 25 fps, P pictures only, frames 10 and 11 missing.
        let order: Vec<u64> = (0..60u64).filter(|i| !(10..12).contains(i)).collect();
        let (all, _) = through(&order, 40 * MS, (5, 1), 1, false);
        let (some, g) = through(&order, 40 * MS, (5, 1), 1, true);
        assert_eq!(all, some);
        // Once the gap made the gate distrust the durations, nothing more is kept from it.
        assert!(g.irregular && g.untrusted_durations);
        let c = g.counts;
        assert_eq!(c.misjudged, 0);
        assert!(c.decode_only + c.left_out >= 6, "{c:?}");
    }
}
