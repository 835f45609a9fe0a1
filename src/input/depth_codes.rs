//! LeRobot 0.6's 12-bit depth codes and their metres (`lerobot/datasets/depth_utils.py`).
//!
//! lerobot writes a depth video (`info.is_depth_map`) as 12-bit codes q in 0..=4095 (HEVC,
//! `gray12le`, lossless x265), quantized from depth d (metres) with the feature's
//! `video.depth_min`, `video.depth_max`, `video.shift` and `video.use_log` (defaults 0.01, 10,
//! 3.5, true):
//!
//! ```text
//! log:    q = clip(rint(4095 · (ln(d + shift) − ln(min + shift)) / (ln(max + shift) − ln(min + shift))), 0, 4095)
//! linear: q = clip(rint(4095 · (d − min) / (max − min)), 0, 4095)
//! ```
//!
//! and reads it back (`dequantize_depth`) as, in float32:
//!
//! ```text
//! log:    d = clamp(exp(q · scale + ln(min + shift)) − shift, min, max),  scale = (ln(max + shift) − ln(min + shift)) / 4095
//! linear: d = clamp(q · scale + min, min, max),                           scale = (max − min) / 4095
//! ```
//!
//! [`DepthQuantization::metres`] computes the same, in the same float32 steps, except that the
//! two clipped codes are **missing depth** (0.0, as in viewbank's own format): code 0 holds
//! every depth at or below `depth_min` (a sensor's 0 = no reading lands there) and code 4095
//! every depth at or beyond `depth_max`, so neither says where the surface is.

/// The largest code (12 bits).
pub const DEPTH_QMAX: u16 = 4095;

/// How a LeRobot depth video's 12-bit codes map to metres (the feature's `info`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DepthQuantization {
    /// `video.depth_min`: the depth at code 0, metres.
    pub depth_min_m: f64,
    /// `video.depth_max`: the depth at code 4095, metres.
    pub depth_max_m: f64,
    /// `video.shift`: added before the logarithm, metres.
    pub shift_m: f64,
    /// `video.use_log`: logarithmic (true) or linear codes.
    pub use_log: bool,
}

impl Default for DepthQuantization {
    /// lerobot's defaults (`lerobot/configs/video.py`).
    fn default() -> Self {
        DepthQuantization {
            depth_min_m: 0.01,
            depth_max_m: 10.0,
            shift_m: 3.5,
            use_log: true,
        }
    }
}

impl DepthQuantization {
    /// Checks the parameters as lerobot does (`depth_min + shift > 0` in log mode), and that
    /// they are finite with `depth_min < depth_max`.
    pub fn validate(&self) -> Result<(), String> {
        let (lo, hi, s) = (self.depth_min_m, self.depth_max_m, self.shift_m);
        if !(lo.is_finite() && hi.is_finite() && s.is_finite()) {
            return Err(format!(
                "depth_min {lo}, depth_max {hi} and shift {s} must be finite numbers (metres)"
            ));
        }
        if lo >= hi {
            return Err(format!(
                "depth_min {lo} m must be less than depth_max {hi} m"
            ));
        }
        if self.use_log && lo + s <= 0.0 {
            return Err(format!(
                "depth_min + shift must be positive for logarithmic codes, got {lo} + {s}"
            ));
        }
        Ok(())
    }

    /// `(scale, offset)` of lerobot's dequantization, computed in f64 as Python does.
    fn scale_offset(&self) -> (f64, f64) {
        let (lo, hi, s) = (self.depth_min_m, self.depth_max_m, self.shift_m);
        if self.use_log {
            let (log_lo, log_hi) = ((lo + s).ln(), (hi + s).ln());
            ((log_hi - log_lo) / f64::from(DEPTH_QMAX), log_lo)
        } else {
            ((hi - lo) / f64::from(DEPTH_QMAX), lo)
        }
    }

    /// Metres for each code, written to `out` (one per code); 0.0 (missing) for the clipped
    /// codes 0 and 4095 and for anything above 4095 (not a 12-bit code).
    pub fn metres(&self, codes: &[u16], out: &mut Vec<f32>) {
        let (scale, offset) = self.scale_offset();
        let (scale, offset, shift) = (scale as f32, offset as f32, self.shift_m as f32);
        let (lo, hi) = (self.depth_min_m as f32, self.depth_max_m as f32);
        out.clear();
        out.extend(codes.iter().map(|&q| {
            if q == 0 || q >= DEPTH_QMAX {
                return 0.0;
            }
            let v = f32::from(q) * scale + offset;
            let d = if self.use_log { v.exp() - shift } else { v };
            d.clamp(lo, hi)
        }));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// lerobot's `quantize_depth` (float64 here), for the round trip.
    fn quantize(q: &DepthQuantization, d: f64) -> u16 {
        let (lo, hi, s) = (q.depth_min_m, q.depth_max_m, q.shift_m);
        let norm = if q.use_log {
            ((d + s).ln() - (lo + s).ln()) / ((hi + s).ln() - (lo + s).ln())
        } else {
            (d - lo) / (hi - lo)
        };
        (norm * f64::from(DEPTH_QMAX))
            .round()
            .clamp(0.0, f64::from(DEPTH_QMAX)) as u16
    }

    #[test]
    fn codes_round_trip_within_half_a_code() {
        for q in [
            DepthQuantization::default(),
            DepthQuantization {
                depth_max_m: 2.0,
                ..Default::default()
            },
            DepthQuantization {
                use_log: false,
                ..Default::default()
            },
        ] {
            q.validate().unwrap();
            let mut out = Vec::new();
            for i in 1..400 {
                let d = q.depth_min_m + (q.depth_max_m - q.depth_min_m) * f64::from(i) / 400.0;
                let code = quantize(&q, d);
                q.metres(&[code], &mut out);
                // Half a code's width at d: the derivative of the inverse map.
                let (scale, _) = q.scale_offset();
                let half = if q.use_log {
                    0.5 * scale * (d + q.shift_m)
                } else {
                    0.5 * scale
                };
                assert!(
                    (f64::from(out[0]) - d).abs() <= half * 1.01 + 1e-6,
                    "{q:?} d {d} code {code} -> {}",
                    out[0]
                );
            }
        }
    }

    #[test]
    fn clipped_codes_are_missing() {
        let q = DepthQuantization::default();
        let mut out = Vec::new();
        q.metres(&[0, 1, 4094, 4095, 5000], &mut out);
        assert_eq!(out[0], 0.0);
        assert!(out[1] > 0.01 && out[2] < 10.0);
        assert_eq!(&out[3..], &[0.0, 0.0]);
    }

    #[test]
    fn bad_parameters_are_refused() {
        let d = DepthQuantization::default();
        for bad in [
            DepthQuantization {
                depth_max_m: 0.01,
                ..d
            },
            DepthQuantization {
                shift_m: -0.01,
                ..d
            },
            DepthQuantization {
                depth_min_m: f64::NAN,
                ..d
            },
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
    }
}
