//! What a training example is: its targets (robot or camera frame, absolute or delta), the
//! validity mask, per-dimension normalization and the train / held-out split.

use crate::actions::{ACTION_DIM, ActionRepr, FrameChange, absolute_to_delta};
use crate::bank::Bank;
use crate::error::{Result, TrainError};
use crate::recipe::Normalization;
use serde::{Deserialize, Serialize};

/// The frame targets are expressed in.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TargetFrame {
    /// The robot base frame (the baseline).
    Robot,
    /// The observing camera's frame (OC-VLA).
    Camera,
}

/// Row-major 4×4 identity.
pub const IDENTITY: [f64; 16] = [
    1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
];

/// How targets are made from a bank frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct TargetSpec {
    /// The frame targets are expressed in (robot or observing camera).
    pub frame: TargetFrame,
    /// Absolute or delta actions.
    pub repr: ActionRepr,
    /// The frame the end-effector part of the state (position + quaternion) is given in; the
    /// gripper value is unchanged.
    pub state_frame: TargetFrame,
}

impl TargetSpec {
    /// The matrix Ψ and the targets use for a view with this `cam_from_robot`: itself for
    /// camera-frame targets, the identity for robot-frame ones.
    pub fn view_matrix(&self, cam_from_robot: &[f64; 16]) -> [f64; 16] {
        match self.frame {
            TargetFrame::Robot => IDENTITY,
            TargetFrame::Camera => *cam_from_robot,
        }
    }

    /// Robot-frame chunk of frame `i` in this representation (delta needs an 8-value state).
    pub fn robot_chunk(&self, bank: &Bank, i: usize) -> Result<Vec<[f64; ACTION_DIM]>> {
        let abs = bank.actions(i);
        match self.repr {
            ActionRepr::Absolute => Ok(abs),
            ActionRepr::Delta => Ok(absolute_to_delta(&abs, &pose_state(bank, i)?)),
        }
    }

    /// The state `s` as the policy sees it from the camera `cam_from_robot` (un-normalized):
    /// unchanged for [`TargetFrame::Robot`]; for [`TargetFrame::Camera`] an 8-value pose state
    /// `[x, y, z, qx, qy, qz, qw, g]` has its position and quaternion mapped into the camera
    /// frame (as an absolute target is, quaternion sign-canonicalized to w ≥ 0) and keeps `g`.
    /// States of another size are rejected by [`TargetSpec::check_state`] before training.
    pub fn view_state(&self, s: &[f32], cam_from_robot: &[f64; 16]) -> Vec<f32> {
        match self.state_frame {
            TargetFrame::Camera if s.len() == ACTION_DIM => {
                let pose: [f64; ACTION_DIM] = std::array::from_fn(|j| f64::from(s[j]));
                FrameChange::robot_to_camera(cam_from_robot, ActionRepr::Absolute)
                    .apply(&pose)
                    .iter()
                    .map(|&x| x as f32)
                    .collect()
            }
            _ => s.to_vec(),
        }
    }

    /// A camera-frame state needs an 8-value pose state (or none at all).
    pub fn check_state(&self, state_dim: Option<usize>) -> Result<()> {
        match (self.state_frame, state_dim) {
            (TargetFrame::Camera, Some(d)) if d != ACTION_DIM => Err(TrainError::Config(format!(
                "a camera-frame state needs an 8-value pose `state` per frame; the bank has {d} values (use --state-frame robot)"
            ))),
            _ => Ok(()),
        }
    }

    /// Targets of frame `i` seen by the camera `cam_from_robot` (un-normalized).
    pub fn targets(
        &self,
        robot_chunk: &[[f64; ACTION_DIM]],
        cam_from_robot: &[f64; 16],
    ) -> Vec<[f64; ACTION_DIM]> {
        FrameChange::robot_to_camera(&self.view_matrix(cam_from_robot), self.repr)
            .apply_chunk(robot_chunk)
    }
}

/// The state of frame `i` as a pose `[x, y, z, qx, qy, qz, qw, gripper]`.
pub fn pose_state(bank: &Bank, i: usize) -> Result<[f64; ACTION_DIM]> {
    match bank.state(i) {
        Some(s) if s.len() == ACTION_DIM => Ok(std::array::from_fn(|j| f64::from(s[j]))),
        _ => Err(TrainError::Config(format!(
            "delta actions need an 8-value pose `state` per frame; the bank has {}",
            bank.state_dim
                .map_or("none".to_string(), |s| format!("{s} values"))
        ))),
    }
}

/// Validity of each chunk position of frame `i` (1 valid, 0 padding): the bank's
/// `action_valid`, which marks positions past an episode's end (LeRobot inputs pad them by
/// repeating the last action, as LeRobot's `action_is_pad`). Banks without it (written before
/// it existed) are all valid: their chunks are complete expert plans.
pub fn valid_mask(bank: &Bank, i: usize) -> Vec<f32> {
    bank.action_valid(i)
        .into_iter()
        .map(|v| if v { 1.0 } else { 0.0 })
        .collect()
}

/// Standard deviations below this are raised to it (a constant dimension normalizes to 0).
pub const STD_FLOOR: f64 = 1e-3;

/// Per-dimension affine normalization `(x − mean) / std` of the targets and the state, fit on
/// the training frames and saved with checkpoints. For z-score `mean`/`std` are the moments;
/// for min-max they are the centre `(max + min)/2` and half-range `(max − min)/2` of each
/// dimension, so the fitted values span [−1, 1]. Which views the statistics cover is the
/// caller's choice ([`ViewSet`]): the views the variant trains on.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normalizer {
    /// Offset of each of the 8 target dimensions (metres for position): the mean (z-score) or
    /// the centre of the range (min-max).
    pub action_mean: [f64; ACTION_DIM],
    /// Scale of each target dimension, at least [`STD_FLOOR`]: the standard deviation
    /// (z-score) or half the range (min-max).
    pub action_std: [f64; ACTION_DIM],
    /// Offset of each state dimension (empty when the bank has no state).
    pub state_mean: Vec<f64>,
    /// Scale of each state dimension, at least [`STD_FLOOR`].
    pub state_std: Vec<f64>,
}

/// Which views' targets (and camera-frame states) the normalization statistics cover.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ViewSet {
    /// The original view only (variants without the synthesized branch).
    Original,
    /// The original and every synthesized view.
    All,
}

impl Normalizer {
    /// Fits z-score statistics over `frames` of `bank`, original and all synthesized views
    /// (what checkpoints before `--normalization` used).
    pub fn fit(bank: &Bank, frames: &[usize], spec: &TargetSpec) -> Result<Normalizer> {
        Self::fit_with(bank, frames, spec, Normalization::Zscore, ViewSet::All)
    }

    /// Fits `kind` statistics over the `views` of `frames` of `bank`.
    pub fn fit_with(
        bank: &Bank,
        frames: &[usize],
        spec: &TargetSpec,
        kind: Normalization,
        views: ViewSet,
    ) -> Result<Normalizer> {
        let mut acc = Stats::new(ACTION_DIM);
        let mut st = Stats::new(bank.state_dim.unwrap_or(0));
        for &i in frames {
            let chunk = spec.robot_chunk(bank, i)?;
            let valid = valid_mask(bank, i);
            let mut mats = vec![bank.cam_from_robot(i)];
            if views == ViewSet::All {
                mats.extend((0..bank.views()).map(|k| bank.cam_k_from_robot(i, k)));
            }
            for m in &mats {
                for (a, v) in spec.targets(&chunk, m).iter().zip(&valid) {
                    if *v > 0.0 {
                        acc.add(a.iter().copied());
                    }
                }
            }
            if let Some(s) = bank.state(i) {
                match spec.state_frame {
                    TargetFrame::Robot => st.add(s.iter().map(|&x| f64::from(x))),
                    TargetFrame::Camera => {
                        for m in &mats {
                            st.add(spec.view_state(&s, m).iter().map(|&x| f64::from(x)));
                        }
                    }
                }
            }
        }
        let (am, asd) = acc.finish(kind);
        let (sm, ssd) = st.finish(kind);
        Ok(Normalizer {
            action_mean: std::array::from_fn(|j| am[j]),
            action_std: std::array::from_fn(|j| asd[j]),
            state_mean: sm,
            state_std: ssd,
        })
    }

    /// Normalizes one position.
    pub fn normalize(&self, a: &[f64; ACTION_DIM]) -> [f32; ACTION_DIM] {
        std::array::from_fn(|j| ((a[j] - self.action_mean[j]) / self.action_std[j]) as f32)
    }

    /// Normalizes a state vector (values beyond the fitted size pass through).
    pub fn normalize_state(&self, s: &[f32]) -> Vec<f32> {
        s.iter()
            .enumerate()
            .map(
                |(j, &x)| match (self.state_mean.get(j), self.state_std.get(j)) {
                    (Some(m), Some(sd)) => ((f64::from(x) - m) / sd) as f32,
                    _ => x,
                },
            )
            .collect()
    }
}

/// Running moments and range of each dimension.
struct Stats {
    /// Samples added.
    count: f64,
    /// Sum of the values, per dimension.
    sum: Vec<f64>,
    /// Sum of their squares, per dimension.
    sum_sq: Vec<f64>,
    /// Smallest value, per dimension.
    min: Vec<f64>,
    /// Largest value, per dimension.
    max: Vec<f64>,
}

impl Stats {
    fn new(d: usize) -> Stats {
        Stats {
            count: 0.0,
            sum: vec![0.0; d],
            sum_sq: vec![0.0; d],
            min: vec![f64::INFINITY; d],
            max: vec![f64::NEG_INFINITY; d],
        }
    }
    fn add(&mut self, x: impl Iterator<Item = f64>) {
        self.count += 1.0;
        for (j, v) in x.enumerate().take(self.sum.len()) {
            self.sum[j] += v;
            self.sum_sq[j] += v * v;
            self.min[j] = self.min[j].min(v);
            self.max[j] = self.max[j].max(v);
        }
    }
    /// Offset and scale (floored at [`STD_FLOOR`]); 0 and 1 with no samples. Z-score: mean and
    /// population std; min-max: centre and half-range.
    fn finish(&self, kind: Normalization) -> (Vec<f64>, Vec<f64>) {
        let d = self.sum.len();
        if self.count == 0.0 {
            return (vec![0.0; d], vec![1.0; d]);
        }
        match kind {
            Normalization::Zscore => {
                let mean: Vec<f64> = self.sum.iter().map(|s| s / self.count).collect();
                let std = self
                    .sum_sq
                    .iter()
                    .zip(&mean)
                    .map(|(q, m)| (q / self.count - m * m).max(0.0).sqrt().max(STD_FLOOR))
                    .collect();
                (mean, std)
            }
            Normalization::Minmax => (0..d)
                .map(|j| {
                    (
                        0.5 * (self.max[j] + self.min[j]),
                        (0.5 * (self.max[j] - self.min[j])).max(STD_FLOOR),
                    )
                })
                .unzip(),
        }
    }
}

/// Which frames train and which are held out for `eval`.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Split {
    /// Bank indices of the training frames.
    pub train: Vec<usize>,
    /// Bank indices of the held-out frames.
    pub heldout: Vec<usize>,
    /// The held-out episodes (frames without an episode count as their own, named by frame id).
    pub heldout_groups: Vec<String>,
}

impl Split {
    /// Rule: group frames by episode, sort the groups by name, hold out the last
    /// ⌈fraction · groups⌉ (at most all but one; none when `fraction` is 0).
    pub fn new(bank: &Bank, fraction: f64) -> Result<Split> {
        if !(0.0..1.0).contains(&fraction) {
            return Err(TrainError::Config(format!(
                "--holdout must be in [0, 1), got {fraction}"
            )));
        }
        let group = |i: usize| bank.episode(i).unwrap_or(bank.frame_id(i)).to_string();
        let mut groups: Vec<String> = (0..bank.len()).map(group).collect();
        groups.sort();
        groups.dedup();
        let n = groups.len();
        let hold = if fraction == 0.0 {
            0
        } else {
            ((fraction * n as f64).ceil() as usize).min(n - 1)
        };
        let heldout_groups = groups[n - hold..].to_vec();
        let (mut train, mut heldout) = (vec![], vec![]);
        for i in 0..bank.len() {
            if heldout_groups.contains(&group(i)) {
                heldout.push(i)
            } else {
                train.push(i)
            }
        }
        Ok(Split {
            train,
            heldout,
            heldout_groups,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(state_frame: TargetFrame) -> TargetSpec {
        TargetSpec {
            frame: TargetFrame::Camera,
            repr: ActionRepr::Absolute,
            state_frame,
        }
    }

    #[test]
    fn camera_frame_state_maps_the_pose_and_keeps_the_gripper() {
        // cam_from_robot: 90° about z, then t = (1, 2, 3).
        let m = [
            0.0, -1.0, 0.0, 1.0, 1.0, 0.0, 0.0, 2.0, 0.0, 0.0, 1.0, 3.0, 0.0, 0.0, 0.0, 1.0,
        ];
        let s = [0.5f32, 0.25, 0.1, 0.0, 0.0, 0.0, 1.0, 0.7];
        let c = spec(TargetFrame::Camera).view_state(&s, &m);
        let want = [0.75, 2.5, 3.1, 0.0, 0.0, std::f32::consts::FRAC_1_SQRT_2];
        for (a, b) in c.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{c:?}");
        }
        assert!((c[6] - std::f32::consts::FRAC_1_SQRT_2).abs() < 1e-6);
        assert_eq!(c[7], 0.7);
        assert_eq!(spec(TargetFrame::Robot).view_state(&s, &m), s.to_vec());
    }

    #[test]
    fn camera_frame_state_needs_a_pose_state() {
        assert!(spec(TargetFrame::Camera).check_state(Some(3)).is_err());
        assert!(spec(TargetFrame::Camera).check_state(Some(8)).is_ok());
        assert!(spec(TargetFrame::Camera).check_state(None).is_ok());
        assert!(spec(TargetFrame::Robot).check_state(Some(3)).is_ok());
    }
}
