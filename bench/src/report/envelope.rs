//! Decimation for plotting in bounded memory: min/max envelopes on one shared time grid.
//!
//! Every series and lane of a report shares one grid of at most `max_buckets` buckets of
//! equal width starting at t = 0. A sample falls into bucket `t / width`; when that index
//! would reach `max_buckets`, adjacent pairs of buckets are merged (in every series at once)
//! and the width doubles, so the grid always covers the session seen so far with between
//! `max_buckets / 2` and `max_buckets` buckets, whatever its length and without knowing it
//! up front. (When the length is known, e.g. from an MCAP's statistics, the initial width is
//! chosen so that no merge happens.) Memory is `O(max_buckets)` per series.
//!
//! A series bucket keeps its minimum and its maximum with their times, so a spike of a single
//! sample survives any number of merges; drawing both in time order per bucket (at most one
//! bucket per pixel) gives the same picture as drawing every sample. A lane (a boolean such
//! as a stage flag) keeps the first and last time it was on in each bucket.
//!
//! Hand-written: plotting crates decimate (if at all) after collecting every sample, which
//! is what a report of a 10-hour session must not do.

/// One bucket of a series: its extremes, with their times.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Bucket {
    t_min_ns: u64,
    v_min: f64,
    t_max_ns: u64,
    v_max: f64,
    /// The series was silent for longer than its gap time before this bucket's first sample.
    gap_before: bool,
}

impl Bucket {
    fn merge(a: Option<Bucket>, b: Option<Bucket>) -> Option<Bucket> {
        match (a, b) {
            (None, x) | (x, None) => x,
            (Some(a), Some(b)) => {
                let (t_min_ns, v_min) = if b.v_min < a.v_min {
                    (b.t_min_ns, b.v_min)
                } else {
                    (a.t_min_ns, a.v_min)
                };
                let (t_max_ns, v_max) = if b.v_max > a.v_max {
                    (b.t_max_ns, b.v_max)
                } else {
                    (a.t_max_ns, a.v_max)
                };
                Some(Bucket {
                    t_min_ns,
                    v_min,
                    t_max_ns,
                    v_max,
                    // A gap inside the merged bucket is narrower than the bucket: invisible.
                    gap_before: a.gap_before,
                })
            }
        }
    }
}

#[derive(Clone, Debug)]
struct SeriesBuckets {
    buckets: Vec<Option<Bucket>>,
    gap_ns: u64,
    last_t_ns: Option<u64>,
    samples: u64,
}

/// A lane bucket: the first and last time the lane was on in it.
type LaneBucket = Option<(u64, u64)>;

#[derive(Clone, Debug)]
struct LaneBuckets {
    buckets: Vec<LaneBucket>,
    hold_ns: u64,
    samples: u64,
}

/// Handle of a series of an [`Envelopes`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SeriesId(usize);

/// Handle of a lane of an [`Envelopes`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LaneId(usize);

/// A drawn point of a series: time (ns) and value.
pub type Point = (u64, f64);

/// Series and lanes decimated on one shared, adaptive time grid (see the module docs).
#[derive(Clone, Debug)]
pub struct Envelopes {
    width_ns: u64,
    max_buckets: usize,
    series: Vec<SeriesBuckets>,
    lanes: Vec<LaneBuckets>,
    end_ns: u64,
}

impl Envelopes {
    /// A grid of at most `max_buckets` (>= 2) buckets, the first `initial_width_ns` wide.
    pub fn new(initial_width_ns: u64, max_buckets: usize) -> Self {
        Envelopes {
            width_ns: initial_width_ns.max(1),
            max_buckets: max_buckets.max(2),
            series: Vec::new(),
            lanes: Vec::new(),
            end_ns: 0,
        }
    }

    /// The initial width that covers `span_ns` with `max_buckets` buckets and no merge.
    pub fn width_for_span(span_ns: u64, max_buckets: usize) -> u64 {
        span_ns.div_ceil(max_buckets.max(2) as u64 - 1).max(1)
    }

    /// A new series; a silence longer than `gap_ns` breaks its line.
    pub fn add_series(&mut self, gap_ns: u64) -> SeriesId {
        self.series.push(SeriesBuckets {
            buckets: Vec::new(),
            gap_ns,
            last_t_ns: None,
            samples: 0,
        });
        SeriesId(self.series.len() - 1)
    }

    /// A new lane; an "on" sample holds for `hold_ns` (its message's period).
    pub fn add_lane(&mut self, hold_ns: u64) -> LaneId {
        self.lanes.push(LaneBuckets {
            buckets: Vec::new(),
            hold_ns,
            samples: 0,
        });
        LaneId(self.lanes.len() - 1)
    }

    /// Current bucket width, ns.
    pub fn width_ns(&self) -> u64 {
        self.width_ns
    }

    /// Latest sample time seen, ns.
    pub fn end_ns(&self) -> u64 {
        self.end_ns
    }

    /// Buckets in use (the highest bucket index with a sample, plus one).
    pub fn buckets_in_use(&self) -> usize {
        let s = self.series.iter().map(|s| s.buckets.len());
        let l = self.lanes.iter().map(|l| l.buckets.len());
        s.chain(l).max().unwrap_or(0)
    }

    /// The bucket of `t_ns`, merging pairs until it fits.
    fn bucket_of(&mut self, t_ns: u64) -> usize {
        self.end_ns = self.end_ns.max(t_ns);
        loop {
            let k = t_ns / self.width_ns;
            if k < self.max_buckets as u64 {
                return k as usize;
            }
            self.merge_pairs();
        }
    }

    fn merge_pairs(&mut self) {
        for s in &mut self.series {
            let n = s.buckets.len();
            let merged: Vec<Option<Bucket>> = (0..n.div_ceil(2))
                .map(|i| {
                    Bucket::merge(
                        s.buckets[2 * i],
                        s.buckets.get(2 * i + 1).copied().flatten(),
                    )
                })
                .collect();
            s.buckets = merged;
        }
        for l in &mut self.lanes {
            let n = l.buckets.len();
            let merged: Vec<LaneBucket> = (0..n.div_ceil(2))
                .map(|i| {
                    match (
                        l.buckets[2 * i],
                        l.buckets.get(2 * i + 1).copied().flatten(),
                    ) {
                        (None, x) | (x, None) => x,
                        (Some((a0, a1)), Some((b0, b1))) => Some((a0.min(b0), a1.max(b1))),
                    }
                })
                .collect();
            l.buckets = merged;
        }
        self.width_ns = self.width_ns.saturating_mul(2);
    }

    /// Add a sample of a series; non-finite values are skipped (and break the line).
    pub fn push(&mut self, id: SeriesId, t_ns: u64, v: f64) {
        if !v.is_finite() {
            self.series[id.0].last_t_ns = None;
            return;
        }
        let k = self.bucket_of(t_ns);
        let s = &mut self.series[id.0];
        s.samples += 1;
        let gap = match s.last_t_ns {
            None => true,
            Some(p) => t_ns.saturating_sub(p) > s.gap_ns,
        };
        s.last_t_ns = Some(t_ns);
        if s.buckets.len() <= k {
            s.buckets.resize(k + 1, None);
        }
        let b = &mut s.buckets[k];
        *b = Some(match *b {
            None => Bucket {
                t_min_ns: t_ns,
                v_min: v,
                t_max_ns: t_ns,
                v_max: v,
                gap_before: gap,
            },
            Some(mut b) => {
                if v < b.v_min {
                    b.v_min = v;
                    b.t_min_ns = t_ns;
                }
                if v > b.v_max {
                    b.v_max = v;
                    b.t_max_ns = t_ns;
                }
                b
            }
        });
    }

    /// Add a sample of a lane.
    pub fn push_lane(&mut self, id: LaneId, t_ns: u64, on: bool) {
        let k = self.bucket_of(t_ns);
        let l = &mut self.lanes[id.0];
        l.samples += 1;
        if l.buckets.len() <= k {
            l.buckets.resize(k + 1, None);
        }
        if on {
            let b = &mut l.buckets[k];
            *b = Some(match *b {
                None => (t_ns, t_ns),
                Some((a, z)) => (a.min(t_ns), z.max(t_ns)),
            });
        }
    }

    /// Samples pushed into a series (including those merged away).
    pub fn samples(&self, id: SeriesId) -> u64 {
        self.series[id.0].samples
    }

    /// Samples pushed into a lane.
    pub fn lane_samples(&self, id: LaneId) -> u64 {
        self.lanes[id.0].samples
    }

    /// The series' drawn points: per bucket its minimum and maximum in time order (one
    /// point when they coincide), split into segments at gaps.
    pub fn segments(&self, id: SeriesId) -> Vec<Vec<Point>> {
        let mut out: Vec<Vec<Point>> = Vec::new();
        for b in self.series[id.0].buckets.iter().flatten() {
            if b.gap_before || out.is_empty() {
                out.push(Vec::new());
            }
            let seg = out.last_mut().expect("pushed above");
            let lo = (b.t_min_ns, b.v_min);
            let hi = (b.t_max_ns, b.v_max);
            if lo == hi {
                seg.push(lo);
            } else if b.t_min_ns <= b.t_max_ns {
                seg.extend([lo, hi]);
            } else {
                seg.extend([hi, lo]);
            }
        }
        out
    }

    /// The series' upper (`upper = true`: per-bucket maxima) or lower edge, split at gaps:
    /// the outline of a band.
    pub fn edge(&self, id: SeriesId, upper: bool) -> Vec<Vec<Point>> {
        let mut out: Vec<Vec<Point>> = Vec::new();
        for b in self.series[id.0].buckets.iter().flatten() {
            if b.gap_before || out.is_empty() {
                out.push(Vec::new());
            }
            let p = if upper {
                (b.t_max_ns, b.v_max)
            } else {
                (b.t_min_ns, b.v_min)
            };
            out.last_mut().expect("pushed above").push(p);
        }
        out
    }

    /// Minimum and maximum of the series, if it has samples.
    pub fn range(&self, id: SeriesId) -> Option<(f64, f64)> {
        self.series[id.0]
            .buckets
            .iter()
            .flatten()
            .fold(None, |acc, b| match acc {
                None => Some((b.v_min, b.v_max)),
                Some((lo, hi)) => Some((f64::min(lo, b.v_min), f64::max(hi, b.v_max))),
            })
    }

    /// The lane's "on" intervals `[from, to)` in ns: runs of adjacent buckets where it was on,
    /// from the first on sample to the last plus the hold time.
    pub fn spans(&self, id: LaneId) -> Vec<(u64, u64)> {
        let l = &self.lanes[id.0];
        let mut out: Vec<(u64, u64)> = Vec::new();
        let mut prev_on = false;
        for b in &l.buckets {
            match *b {
                Some((a, z)) => {
                    let end = z.saturating_add(l.hold_ns).min(self.end_ns.max(z));
                    match out.last_mut() {
                        Some(last) if prev_on => last.1 = end.max(last.1),
                        _ => out.push((a, end.max(a))),
                    }
                    prev_on = true;
                }
                None => prev_on = false,
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const S: u64 = 1_000_000_000;

    #[test]
    fn a_single_sample_spike_survives_decimation_of_ten_hours() {
        let mut e = Envelopes::new(100_000_000, 1000);
        let id = e.add_series(S);
        let n = 10 * 36_000u64; // 10 h at 100 ms
        for k in 0..n {
            let t = k * 100_000_000;
            let v = if k == 123_457 {
                50.0
            } else if k == 300_001 {
                -40.0
            } else {
                (k as f64 * 0.01).sin()
            };
            e.push(id, t, v);
        }
        assert!(e.buckets_in_use() <= 1000 && e.buckets_in_use() > 500);
        let pts: Vec<Point> = e.segments(id).concat();
        assert!(pts.len() <= 2000, "{} points", pts.len());
        assert!(
            pts.contains(&(123_457 * 100_000_000, 50.0)),
            "the spike is lost"
        );
        assert!(
            pts.contains(&(300_001 * 100_000_000, -40.0)),
            "the dip is lost"
        );
        assert_eq!(e.range(id), Some((-40.0, 50.0)));
        assert_eq!(e.samples(id), n);
        assert_eq!(e.segments(id).len(), 1, "no gap in a regular series");
    }

    #[test]
    fn points_are_in_time_order_and_a_silence_breaks_the_line() {
        let mut e = Envelopes::new(1, 64);
        let id = e.add_series(2 * S);
        for k in 0..100u64 {
            e.push(id, k * S / 10, (k % 7) as f64);
        }
        for k in 0..100u64 {
            e.push(id, 60 * S + k * S / 10, -((k % 5) as f64));
        }
        let segs = e.segments(id);
        assert_eq!(segs.len(), 2, "the 50 s silence is a gap");
        for s in &segs {
            assert!(s.windows(2).all(|w| w[0].0 <= w[1].0), "not in time order");
        }
        // A NaN also breaks the line.
        e.push(id, 71 * S, f64::NAN);
        e.push(id, 71 * S + 1, 1.0);
        assert_eq!(e.segments(id).len(), 3);
    }

    #[test]
    fn lane_spans_merge_adjacent_buckets_and_hold_the_last_sample() {
        let mut e = Envelopes::new(S, 100);
        let l = e.add_lane(S / 10);
        for k in 0..600u64 {
            let t = k * S / 10;
            // on from 10.0 s to 19.9 s, and for one sample at 40.0 s
            e.push_lane(l, t, (100..200).contains(&k) || k == 400);
        }
        assert_eq!(
            e.spans(l),
            vec![(10 * S, 20 * S), (40 * S, 40 * S + S / 10)]
        );
        assert_eq!(e.lane_samples(l), 600);
    }

    proptest! {
        #[test]
        fn envelope_extremes_equal_the_data_extremes_and_memory_is_bounded(
            vals in proptest::collection::vec(-1e6f64..1e6, 1..3000),
            step in 1u64..10_000_000,
            max_buckets in 2usize..300,
        ) {
            let mut e = Envelopes::new(1, max_buckets);
            let id = e.add_series(u64::MAX);
            for (k, &v) in vals.iter().enumerate() {
                e.push(id, k as u64 * step, v);
            }
            prop_assert!(e.buckets_in_use() <= max_buckets);
            let lo = vals.iter().copied().fold(f64::INFINITY, f64::min);
            let hi = vals.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            prop_assert_eq!(e.range(id), Some((lo, hi)));
            let pts = e.segments(id).concat();
            prop_assert!(pts.len() <= 2 * max_buckets);
            // Every drawn point is a sample.
            for (t, v) in pts {
                prop_assert_eq!(vals[(t / step) as usize], v);
            }
        }
    }
}
