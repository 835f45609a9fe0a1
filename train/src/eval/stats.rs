//! The error arithmetic of `eval`: the pose errors of one position, success, the running sums
//! that become [`ErrorStats`], and the order statistics, spread and correlation they report.

use super::report::ErrorStats;
use crate::actions::ACTION_DIM;

/// Translation error in cm and rotation error in degrees of one position.
pub(super) fn pose_errors(p: &[f64; ACTION_DIM], t: &[f64; ACTION_DIM]) -> (f64, f64) {
    let cm = (0..3).map(|j| (p[j] - t[j]).powi(2)).sum::<f64>().sqrt() * 100.0;
    let nq = |a: &[f64; ACTION_DIM]| (3..7).map(|j| a[j] * a[j]).sum::<f64>().sqrt().max(1e-12);
    let dot = (3..7).map(|j| p[j] * t[j]).sum::<f64>().abs() / (nq(p) * nq(t));
    (cm, 2.0 * dot.min(1.0).acos().to_degrees())
}

/// Whether a final target is a success: within `radius_cm` of the expert's, and the gripper
/// command on the expert's side of 0.5 (closed below, open at or above).
pub fn is_success(p: &[f64; ACTION_DIM], t: &[f64; ACTION_DIM], radius_cm: f64) -> bool {
    let (cm, _) = pose_errors(p, t);
    cm <= radius_cm && (p[7] < 0.5) == (t[7] < 0.5)
}

/// The running sums of one kind of view (original or synthesized) that [`ErrorSums::finish`]
/// turns into [`ErrorStats`].
#[derive(Default)]
pub(super) struct ErrorSums {
    /// Sum of the translation errors over the valid positions, cm.
    translation_cm_sum: f64,
    /// Sum of their rotation errors, degrees.
    rotation_deg_sum: f64,
    /// Sum of their gripper errors.
    gripper_sum: f64,
    /// Valid positions summed.
    positions: usize,
    /// Sum of the final targets' translation errors, cm.
    final_translation_cm_sum: f64,
    /// Sum of the final targets' rotation errors, degrees.
    final_rotation_deg_sum: f64,
    /// Final targets that are a success ([`is_success`]).
    successes: usize,
    /// Chunks scored (one final target each).
    chunks: usize,
    /// Each chunk's final translation error, cm.
    final_translation_errors_cm: Vec<f64>,
    /// Each chunk's final predicted and expert positions (for `--diagnose`).
    pub(super) finals: Vec<([f64; ACTION_DIM], [f64; ACTION_DIM])>,
}

impl ErrorSums {
    /// Adds the errors of one valid position, prediction `p` against target `t`.
    pub(super) fn add(&mut self, p: &[f64; ACTION_DIM], t: &[f64; ACTION_DIM]) {
        let (cm, deg) = pose_errors(p, t);
        self.translation_cm_sum += cm;
        self.rotation_deg_sum += deg;
        self.gripper_sum += (p[7] - t[7]).abs();
        self.positions += 1;
    }

    /// Adds a chunk's final target `p` against the expert's `t`.
    pub(super) fn add_final(
        &mut self,
        p: &[f64; ACTION_DIM],
        t: &[f64; ACTION_DIM],
        radius_cm: f64,
    ) {
        let (cm, deg) = pose_errors(p, t);
        self.final_translation_cm_sum += cm;
        self.final_rotation_deg_sum += deg;
        self.final_translation_errors_cm.push(cm);
        self.finals.push((*p, *t));
        self.successes += usize::from(is_success(p, t, radius_cm));
        self.chunks += 1;
    }

    /// The means, order statistics and success rate.
    pub(super) fn finish(&self) -> ErrorStats {
        let n = self.positions.max(1) as f64;
        let c = self.chunks.max(1) as f64;
        ErrorStats {
            translation_cm: self.translation_cm_sum / n,
            rotation_deg: self.rotation_deg_sum / n,
            gripper: self.gripper_sum / n,
            positions: self.positions,
            final_translation_cm: self.final_translation_cm_sum / c,
            final_translation_cm_median: median(&self.final_translation_errors_cm),
            final_translation_cm_p90: quantile(&self.final_translation_errors_cm, 0.9),
            final_rotation_deg: self.final_rotation_deg_sum / c,
            success_rate: self.successes as f64 / c,
            chunks: self.chunks,
        }
    }
}

/// The nearest-rank `q`-quantile (⌈q·n⌉-th smallest) of `v`; 0 when empty.
pub fn quantile(v: &[f64], q: f64) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let rank = ((q * s.len() as f64).ceil() as usize).clamp(1, s.len());
    s[rank - 1]
}

/// The median of `v` (the mean of the two middle values for an even count); 0 when empty.
pub fn median(v: &[f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let m = s.len() / 2;
    if s.len() % 2 == 1 {
        s[m]
    } else {
        0.5 * (s[m - 1] + s[m])
    }
}

/// RMS distance (cm) of positions from their mean.
pub(super) fn spread_cm(points: &[[f64; 3]]) -> f64 {
    let n = points.len().max(1) as f64;
    let mean: [f64; 3] = std::array::from_fn(|j| points.iter().map(|p| p[j]).sum::<f64>() / n);
    let ss: f64 = points
        .iter()
        .map(|p| (0..3).map(|j| (p[j] - mean[j]).powi(2)).sum::<f64>())
        .sum();
    (ss / n).sqrt() * 100.0
}

/// Pearson correlation of two series (0 when either is constant).
pub fn pearson(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len()).max(1) as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let cov: f64 = a.iter().zip(b).map(|(x, y)| (x - ma) * (y - mb)).sum();
    let va: f64 = a.iter().map(|x| (x - ma).powi(2)).sum();
    let vb: f64 = b.iter().map(|y| (y - mb).powi(2)).sum();
    if va <= 0.0 || vb <= 0.0 {
        return 0.0;
    }
    cov / (va * vb).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_and_p90_are_nearest_rank() {
        let v: Vec<f64> = (1..=10).map(f64::from).collect();
        assert_eq!(median(&v), 5.5);
        assert_eq!(quantile(&v, 0.9), 9.0);
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(quantile(&[], 0.9), 0.0);
        assert!((pearson(&[1.0, 2.0, 3.0], &[2.0, 4.0, 6.5]) - 0.9986).abs() < 1e-3);
        assert_eq!(pearson(&[1.0, 1.0], &[1.0, 2.0]), 0.0);
    }

    #[test]
    fn success_needs_radius_and_gripper_side() {
        let t = [0.5, 0.0, 0.1, 1.0, 0.0, 0.0, 0.0, 0.0];
        let mut p = t;
        p[0] += 0.019; // 1.9 cm
        assert!(is_success(&p, &t, 2.0));
        p[7] = 0.49;
        assert!(is_success(&p, &t, 2.0));
        p[7] = 0.5; // open: wrong side
        assert!(!is_success(&p, &t, 2.0));
        p[7] = 0.0;
        p[0] = t[0] + 0.021;
        assert!(!is_success(&p, &t, 2.0));
        assert!(is_success(&p, &t, 2.5));
    }
}
