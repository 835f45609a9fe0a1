//! One frame under evaluation: the policy's inputs for its views, and the Ψ-decode of the
//! chunks sampled for them back to robot-frame absolute positions.

use crate::actions::{ACTION_DIM, ActionRepr, delta_to_absolute};
use crate::bank::Bank;
use crate::checkpoint::CheckpointMeta;
use crate::data::{TargetSpec, pose_state};
use crate::error::Result;
use crate::inference::ChunkSampler;
use crate::loader::{push_chw, push_mask};
use crate::trainer::psi;
use candle_core::{DType, Device, Tensor};

/// What scoring one frame needs.
pub(super) struct FrameEval<'a> {
    pub(super) bank: &'a Bank,
    pub(super) meta: &'a CheckpointMeta,
    pub(super) spec: &'a TargetSpec,
    pub(super) sampler: &'a ChunkSampler<'a>,
    pub(super) device: &'a Device,
    pub(super) success_radius_cm: f64,
}

impl FrameEval<'_> {
    /// The policy's inputs for frame `i`: its original view and, with `synth`, its K
    /// synthesized views — their `cam_from_robot` / `cam_k_from_robot`, the images `[n, C, H, W]`
    /// (with the validity-mask plane when the policy takes one) and the normalized state
    /// `[n, S]`, which each view sees in its own frame when the state is camera-frame.
    pub(super) fn inputs(
        &self,
        i: usize,
        synth: bool,
    ) -> Result<(Vec<[f64; 16]>, Tensor, Option<Tensor>)> {
        let FrameEval {
            bank,
            meta,
            spec,
            device,
            ..
        } = *self;
        let (h, w) = bank.image_size();
        let views = if synth { bank.views() } else { 0 };
        let mut mats = vec![bank.cam_from_robot(i)];
        mats.extend((0..views).map(|k| bank.cam_k_from_robot(i, k)));
        let n = mats.len();
        let ch = meta.policy.image_channels();
        let mut images = Vec::with_capacity(n * ch * h * w);
        push_chw(bank.source_image(i), h, w, &mut images);
        if meta.policy.mask_channel {
            push_mask(None, h, w, &mut images);
        }
        for k in 0..views {
            push_chw(bank.view(i, k), h, w, &mut images);
            if meta.policy.mask_channel {
                push_mask(Some(bank.mask(i, k)), h, w, &mut images);
            }
        }
        let images = Tensor::from_vec(images, (n, ch, h, w), device)?;
        let state = match bank.state(i) {
            Some(s) if meta.policy.state_dim > 0 => {
                let rows: Vec<f32> = mats
                    .iter()
                    .flat_map(|m| meta.normalizer.normalize_state(&spec.view_state(&s, m)))
                    .collect();
                Some(Tensor::from_vec(rows, (n, meta.policy.state_dim), device)?)
            }
            _ => None,
        };
        Ok((mats, images, state))
    }

    /// Ψ of the normalized chunks `[n, T, 8]` sampled for frame `i`'s views, view v seen from
    /// `mats[v]` (as [`FrameEval::inputs`] returns them): each view's T robot-frame positions,
    /// delta chunks integrated from the frame's state.
    pub(super) fn robot_positions(
        &self,
        i: usize,
        chunk: &Tensor,
        mats: &[[f64; 16]],
    ) -> Result<Vec<Vec<[f64; ACTION_DIM]>>> {
        let FrameEval {
            bank, meta, spec, ..
        } = *self;
        let psi_mats: Vec<f64> = mats.iter().flat_map(|m| spec.view_matrix(m)).collect();
        let robot = psi(chunk, &meta.normalizer, &psi_mats, spec.repr)?
            .to_dtype(DType::F64)?
            .flatten_all()?
            .to_vec1::<f64>()?;
        let start = match spec.repr {
            ActionRepr::Delta => Some(pose_state(bank, i)?),
            ActionRepr::Absolute => None,
        };
        let per_view = chunk.dim(1)? * ACTION_DIM;
        Ok(robot
            .chunks_exact(per_view)
            .map(|view| {
                let pred: Vec<[f64; ACTION_DIM]> = view
                    .chunks_exact(ACTION_DIM)
                    .map(|c| std::array::from_fn(|j| c[j]))
                    .collect();
                match &start {
                    Some(state) => delta_to_absolute(&pred, state),
                    None => pred,
                }
            })
            .collect())
    }
}
