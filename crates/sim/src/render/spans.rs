//! Which pixels of a row lie near a polygon's boundary: the row's line meets each edge's
//! capsule (the points within `reach` of the segment) in one interval, since a capsule is
//! convex, so a row's near pixels are a few runs of columns — found without visiting the
//! others.

/// Columns `first..=last` of one row, near the edges in `edges` (bit `i`: edge `i`; all bits
/// set when the polygon has more edges than a mask holds).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) struct Run {
    pub first: usize,
    pub last: usize,
    pub edges: u64,
}

/// The bit of edge `i` in a [`Run`]'s mask: every bit from the 64th edge on, so a mask stays a
/// superset of the edges it stands for.
pub(super) fn edge_bit(i: usize) -> u64 {
    if i < 64 { 1 << i } else { u64::MAX }
}

/// The x range (pixel units) of the points of the row `y` within `reach` of the segment
/// `a`–`b`, if any: the union of the row's chords of the two end discs and its stretch inside
/// the band along the segment (the capsule is their union, and convex, so this is one range).
pub(super) fn capsule_span(a: (f64, f64), b: (f64, f64), y: f64, reach: f64) -> Option<(f64, f64)> {
    let mut span: Option<(f64, f64)> = None;
    let mut join = |lo: f64, hi: f64| {
        if lo <= hi {
            span = Some(span.map_or((lo, hi), |(l, h)| (l.min(lo), h.max(hi))));
        }
    };
    for (px, py) in [a, b] {
        let half_chord_sq = reach * reach - (y - py) * (y - py);
        if half_chord_sq >= 0.0 {
            let h = half_chord_sq.sqrt();
            join(px - h, px + h);
        }
    }
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let len = (dx * dx + dy * dy).sqrt();
    let (mut lo, mut hi) = (f64::NEG_INFINITY, f64::INFINITY);
    // Across the segment: |dx·(y − a.y) − dy·(x − a.x)| ≤ reach·len.
    let k = dx * (y - a.1);
    narrow(
        -dy,
        a.0,
        (-reach * len - k, reach * len - k),
        (&mut lo, &mut hi),
    );
    // Along it: 0 ≤ dx·(x − a.x) + dy·(y − a.y) ≤ len².
    let m = dy * (y - a.1);
    narrow(dx, a.0, (-m, len * len - m), (&mut lo, &mut hi));
    join(lo, hi);
    span
}

/// Narrows `[lo, hi]` to the `x` with `coef·(x − x0)` in `[min, max]`.
fn narrow(coef: f64, x0: f64, (min, max): (f64, f64), (lo, hi): (&mut f64, &mut f64)) {
    if coef == 0.0 {
        if !(min <= 0.0 && 0.0 <= max) {
            (*lo, *hi) = (f64::INFINITY, f64::NEG_INFINITY);
        }
        return;
    }
    let (t0, t1) = if coef > 0.0 {
        (min / coef, max / coef)
    } else {
        (max / coef, min / coef)
    };
    *lo = lo.max(x0 + t0);
    *hi = hi.min(x0 + t1);
}

/// The columns of `cols` whose centres (`c + ½`) lie in the x range `lo..=hi`.
pub(super) fn columns(
    (lo, hi): (f64, f64),
    cols: &std::ops::Range<usize>,
) -> Option<(usize, usize)> {
    let first = (lo - 0.5).ceil().max(cols.start as f64);
    let last = (hi - 0.5).floor().min(cols.end as f64 - 1.0);
    (first <= last).then_some((first as usize, last as usize))
}

/// Sorts `runs` and merges those that overlap or touch, their edge masks joined.
pub(super) fn merge(runs: &mut Vec<Run>) {
    runs.sort_unstable_by_key(|r| r.first);
    let mut merged = 0;
    for i in 0..runs.len() {
        let run = runs[i];
        if merged > 0 && run.first <= runs[merged - 1].last + 1 {
            let last = &mut runs[merged - 1];
            last.last = last.last.max(run.last);
            last.edges |= run.edges;
        } else {
            runs[merged] = run;
            merged += 1;
        }
    }
    runs.truncate(merged);
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Hand-worked: a horizontal segment from (2, 5) to (8, 5) with reach 1. On its own line
    /// the capsule spans 1..9; one unit off (y = 6) it is the band alone, 2..8, the end discs
    /// touching it at single points; at y = 5.6 the discs add 0.8 either side; beyond the
    /// reach there is nothing.
    #[test]
    fn a_horizontal_segment_is_spanned_by_hand() {
        let (a, b) = ((2.0, 5.0), (8.0, 5.0));
        assert_eq!(capsule_span(a, b, 5.0, 1.0), Some((1.0, 9.0)));
        assert_eq!(capsule_span(a, b, 6.0, 1.0), Some((2.0, 8.0)));
        let (lo, hi) = capsule_span(a, b, 5.6, 1.0).unwrap();
        assert!(
            (lo - 1.2).abs() < 1e-12 && (hi - 8.8).abs() < 1e-12,
            "{lo} {hi}"
        );
        assert_eq!(capsule_span(a, b, 6.5, 1.0), None);
    }

    /// A slanted segment against brute force: every x the span gives is within reach, and
    /// every x within reach on a fine grid lies in the span.
    #[test]
    fn a_slanted_segment_matches_the_distance_on_a_grid() {
        let (a, b, reach) = ((1.0, 1.0), (4.0, 3.0), 0.7);
        let distance = |x: f64, y: f64| {
            let (dx, dy) = (b.0 - a.0, b.1 - a.1);
            let t = (((x - a.0) * dx + (y - a.1) * dy) / (dx * dx + dy * dy)).clamp(0.0, 1.0);
            ((x - a.0 - t * dx).powi(2) + (y - a.1 - t * dy).powi(2)).sqrt()
        };
        for j in 0..60 {
            let y = -0.5 + j as f64 * 0.1;
            let span = capsule_span(a, b, y, reach);
            for i in 0..800 {
                let x = -1.0 + i as f64 * 0.01;
                let near = distance(x, y) <= reach - 1e-9;
                let far = distance(x, y) > reach + 1e-9;
                let in_span = span.is_some_and(|(lo, hi)| lo <= x && x <= hi);
                assert!(
                    (in_span || !near) && !(in_span && far),
                    "x {x} y {y} {span:?}"
                );
            }
        }
    }

    #[test]
    fn runs_merge_where_they_overlap_or_touch() {
        let run = |first, last, edges| Run { first, last, edges };
        let mut runs = vec![
            run(9, 12, 4),
            run(0, 3, 1),
            run(4, 5, 2),
            run(20, 21, 8),
            run(10, 11, 16),
        ];
        merge(&mut runs);
        assert_eq!(runs, vec![run(0, 5, 3), run(9, 12, 20), run(20, 21, 8)]);
        assert_eq!(columns((2.4, 5.6), &(0..10)), Some((2, 5)));
        assert_eq!(columns((2.6, 3.4), &(0..10)), None);
        assert_eq!(columns((-3.0, 30.0), &(1..10)), Some((1, 9)));
    }
}
