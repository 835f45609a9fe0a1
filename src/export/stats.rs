//! Feature statistics as lerobot writes them (`meta/stats.json` and the episodes'
//! `stats/<feature>/<stat>` columns): min, max, mean, std (population), count and the
//! quantiles q01, q10, q50, q90, q99 — exact per episode (linear interpolation between order
//! statistics, numpy's default), and across episodes aggregated the way lerobot's
//! `aggregate_feature_stats` does (count-weighted mean, pooled variance, count-weighted
//! quantiles).

use serde_json::{Value, json};

/// The quantiles lerobot records, with their keys.
pub const QUANTILES: [(&str, f64); 5] = [
    ("q01", 0.01),
    ("q10", 0.10),
    ("q50", 0.50),
    ("q90", 0.90),
    ("q99", 0.99),
];

/// How a feature's statistics are shaped.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StatShape {
    /// One statistic per element of a vector (or of the last axis of a matrix).
    Vector,
    /// Integer scalars: min and max stay integers.
    Int,
    /// An RGB image: one statistic per channel, shaped (3, 1, 1), values in [0, 1].
    Image,
}

/// Statistics of one feature over one episode (or aggregated over many).
#[derive(Clone, Debug, PartialEq)]
pub struct FeatureStats {
    /// Shape of the statistics.
    pub shape: StatShape,
    /// Per slot.
    pub min: Vec<f64>,
    /// Per slot.
    pub max: Vec<f64>,
    /// Per slot.
    pub mean: Vec<f64>,
    /// Per slot (population standard deviation).
    pub std: Vec<f64>,
    /// Frames counted.
    pub count: u64,
    /// Per quantile of [`QUANTILES`], per slot.
    pub quantiles: Vec<Vec<f64>>,
}

/// Collects a numeric feature's values over one episode.
#[derive(Clone, Debug)]
pub struct ValueStats {
    shape: StatShape,
    slots: usize,
    values: Vec<Vec<f64>>,
    count: u64,
}

impl ValueStats {
    /// `slots` statistics: a value's slot is its position modulo `slots` (the last axis of a
    /// row-major matrix, as lerobot reduces matrices over all but their last axis).
    pub fn new(shape: StatShape, slots: usize) -> Self {
        ValueStats {
            shape,
            slots,
            values: vec![Vec::new(); slots],
            count: 0,
        }
    }

    /// Adds one frame's values.
    pub fn push(&mut self, row: &[f64]) {
        for (i, &v) in row.iter().enumerate() {
            self.values[i % self.slots].push(v);
        }
        self.count += 1;
    }

    /// The episode's statistics (and resets the collector).
    pub fn take(&mut self) -> FeatureStats {
        let mut out = empty(self.shape, self.slots, self.count);
        for (s, vals) in self.values.iter_mut().enumerate() {
            vals.sort_by(f64::total_cmp);
            let n = vals.len();
            if n == 0 {
                continue;
            }
            out.min[s] = vals[0];
            out.max[s] = vals[n - 1];
            let mean = vals.iter().sum::<f64>() / n as f64;
            out.mean[s] = mean;
            out.std[s] = (vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n as f64).sqrt();
            for (q, (_, p)) in QUANTILES.iter().enumerate() {
                out.quantiles[q][s] = interpolate(n, *p, |i| vals[i]);
            }
            vals.clear();
        }
        self.count = 0;
        out
    }
}

/// Collects an RGB8 image feature over one episode: a histogram per channel, so the
/// quantiles are exact whatever the number of pixels.
#[derive(Clone, Debug)]
pub struct ImageStats {
    hist: [[u64; 256]; 3],
    count: u64,
}

impl Default for ImageStats {
    fn default() -> Self {
        ImageStats {
            hist: [[0; 256]; 3],
            count: 0,
        }
    }
}

impl ImageStats {
    /// Adds one RGB8 `[H, W, 3]` frame.
    pub fn push(&mut self, rgb: &[u8]) {
        for px in rgb.chunks_exact(3) {
            self.hist[0][px[0] as usize] += 1;
            self.hist[1][px[1] as usize] += 1;
            self.hist[2][px[2] as usize] += 1;
        }
        self.count += 1;
    }

    /// The episode's statistics in [0, 1] (and resets the collector).
    pub fn take(&mut self) -> FeatureStats {
        let mut out = empty(StatShape::Image, 3, self.count);
        for (c, h) in self.hist.iter().enumerate() {
            let n: u64 = h.iter().sum();
            if n == 0 {
                continue;
            }
            let value = |rank: usize| -> f64 {
                let mut seen = 0u64;
                for (v, &k) in h.iter().enumerate() {
                    seen += k;
                    if seen > rank as u64 {
                        return v as f64 / 255.0;
                    }
                }
                1.0
            };
            out.min[c] = value(0);
            out.max[c] = value(n as usize - 1);
            let mean = h
                .iter()
                .enumerate()
                .map(|(v, &k)| v as f64 * k as f64)
                .sum::<f64>()
                / n as f64
                / 255.0;
            out.mean[c] = mean;
            let var = h
                .iter()
                .enumerate()
                .map(|(v, &k)| (v as f64 / 255.0 - mean).powi(2) * k as f64)
                .sum::<f64>()
                / n as f64;
            out.std[c] = var.sqrt();
            for (q, (_, p)) in QUANTILES.iter().enumerate() {
                out.quantiles[q][c] = interpolate(n as usize, *p, value);
            }
        }
        *self = ImageStats::default();
        out
    }
}

fn empty(shape: StatShape, slots: usize, count: u64) -> FeatureStats {
    FeatureStats {
        shape,
        min: vec![0.0; slots],
        max: vec![0.0; slots],
        mean: vec![0.0; slots],
        std: vec![0.0; slots],
        count,
        quantiles: vec![vec![0.0; slots]; QUANTILES.len()],
    }
}

/// numpy's default ("linear") quantile of `n` sorted values read through `at`.
fn interpolate(n: usize, p: f64, at: impl Fn(usize) -> f64) -> f64 {
    let pos = p * (n - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(n - 1);
    let (a, b) = (at(lo), at(hi));
    a + (b - a) * (pos - lo as f64)
}

/// Aggregates per-episode statistics as lerobot's `aggregate_feature_stats` does.
pub fn aggregate(parts: &[FeatureStats]) -> Option<FeatureStats> {
    let first = parts.first()?;
    let slots = first.mean.len();
    let total: u64 = parts.iter().map(|p| p.count).sum();
    let mut out = empty(first.shape, slots, total);
    if total == 0 {
        return Some(out);
    }
    let t = total as f64;
    for s in 0..slots {
        out.min[s] = parts.iter().map(|p| p.min[s]).fold(f64::INFINITY, f64::min);
        out.max[s] = parts
            .iter()
            .map(|p| p.max[s])
            .fold(f64::NEG_INFINITY, f64::max);
        let mean = parts
            .iter()
            .map(|p| p.mean[s] * p.count as f64)
            .sum::<f64>()
            / t;
        out.mean[s] = mean;
        let var = parts
            .iter()
            .map(|p| (p.std[s].powi(2) + (p.mean[s] - mean).powi(2)) * p.count as f64)
            .sum::<f64>()
            / t;
        out.std[s] = var.sqrt();
        for q in 0..QUANTILES.len() {
            out.quantiles[q][s] = parts
                .iter()
                .map(|p| p.quantiles[q][s] * p.count as f64)
                .sum::<f64>()
                / t;
        }
    }
    Some(out)
}

impl FeatureStats {
    /// The `stats.json` entry: `{"min": ..., ..., "count": [n], "q01": ...}`.
    pub fn to_json(&self) -> Value {
        let v = |x: &[f64]| self.shaped(x);
        let mut m = serde_json::Map::new();
        m.insert("min".into(), self.extreme(&self.min));
        m.insert("max".into(), self.extreme(&self.max));
        m.insert("mean".into(), v(&self.mean));
        m.insert("std".into(), v(&self.std));
        m.insert("count".into(), json!([self.count]));
        for (q, (key, _)) in QUANTILES.iter().enumerate() {
            m.insert((*key).into(), v(&self.quantiles[q]));
        }
        Value::Object(m)
    }

    fn shaped(&self, x: &[f64]) -> Value {
        match self.shape {
            StatShape::Image => Value::Array(x.iter().map(|&c| json!([[c]])).collect()),
            _ => json!(x),
        }
    }

    fn extreme(&self, x: &[f64]) -> Value {
        match self.shape {
            StatShape::Int => json!(x.iter().map(|&v| v as i64).collect::<Vec<_>>()),
            _ => self.shaped(x),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_follow_numpy_linear_interpolation() {
        let mut s = ValueStats::new(StatShape::Vector, 1);
        for v in [4.0, 1.0, 3.0, 2.0] {
            s.push(&[v]);
        }
        let st = s.take();
        // numpy.quantile([1,2,3,4], [.01,.1,.5,.9,.99]) = 1.03, 1.3, 2.5, 3.7, 3.97
        let want = [1.03, 1.3, 2.5, 3.7, 3.97];
        for (q, w) in want.iter().enumerate() {
            assert!(
                (st.quantiles[q][0] - w).abs() < 1e-12,
                "{q}: {:?}",
                st.quantiles[q]
            );
        }
        assert_eq!((st.min[0], st.max[0], st.mean[0]), (1.0, 4.0, 2.5));
        assert!((st.std[0] - 1.25f64.sqrt()).abs() < 1e-12);
        assert_eq!(st.count, 4);
    }

    #[test]
    fn matrices_reduce_over_all_but_the_last_axis() {
        let mut s = ValueStats::new(StatShape::Vector, 2);
        s.push(&[1.0, 10.0, 3.0, 30.0]); // a 2x2 matrix, row-major
        let st = s.take();
        assert_eq!(st.min, vec![1.0, 10.0]);
        assert_eq!(st.max, vec![3.0, 30.0]);
    }

    #[test]
    fn image_histogram_matches_sorting_the_pixels() {
        let rgb: Vec<u8> = (0..300u32).map(|i| (i * 37 % 256) as u8).collect();
        let mut h = ImageStats::default();
        h.push(&rgb);
        let st = h.take();
        let mut v = ValueStats::new(StatShape::Vector, 3);
        for px in rgb.chunks_exact(3) {
            v.push(&px.iter().map(|&c| c as f64 / 255.0).collect::<Vec<_>>());
        }
        let want = v.take();
        for c in 0..3 {
            assert!((st.mean[c] - want.mean[c]).abs() < 1e-12);
            assert!((st.std[c] - want.std[c]).abs() < 1e-9);
            for q in 0..QUANTILES.len() {
                assert!((st.quantiles[q][c] - want.quantiles[q][c]).abs() < 1e-12);
            }
        }
        assert_eq!(st.count, 1, "count is frames, not pixels");
    }

    #[test]
    fn aggregation_pools_the_variance() {
        let mut a = ValueStats::new(StatShape::Vector, 1);
        let mut b = ValueStats::new(StatShape::Vector, 1);
        let mut all = ValueStats::new(StatShape::Vector, 1);
        for v in [1.0, 2.0, 3.0] {
            a.push(&[v]);
            all.push(&[v]);
        }
        for v in [10.0, 20.0] {
            b.push(&[v]);
            all.push(&[v]);
        }
        let agg = aggregate(&[a.take(), b.take()]).unwrap();
        let want = all.take();
        assert!((agg.mean[0] - want.mean[0]).abs() < 1e-12);
        assert!((agg.std[0] - want.std[0]).abs() < 1e-12);
        assert_eq!((agg.min[0], agg.max[0], agg.count), (1.0, 20.0, 5));
    }
}
