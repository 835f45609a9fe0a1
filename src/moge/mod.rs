//! MoGe-2 geometry through ONNX Runtime: monocular metric point maps for frames without depth.
//!
//! Model contract (ONNX export of microsoft/MoGe `MoGeModel.forward`): inputs `image`
//! `[B,3,H,W]` RGB in [0, 1] (normalization is inside the model) and `num_tokens` i64 `[]`;
//! outputs `points` `[B,H,W,3]` (affine-invariant: z up to an unknown shift), `mask`
//! `[B,H,W]` (probability; valid > 0.5), `metric_scale` `[B]`, and optionally `normal`. The
//! flavours that load — dynamic or fixed H×W, dynamic or fixed batch, with or without
//! `num_tokens`, float32 or float16 — are detected from the metadata ([`contract`]).
//!
//! The model runs at the frame's source size, or with `--model-max-side N` on the long side, or
//! at a fixed export's size ([`source::InferenceSize`]). Post-processing ([`postprocess`]) uses
//! the *calibrated* K scaled to that size: `focal = 2·fx/√(W²+H²)`, the shift solved on a 64×64
//! nearest-downsampled map, `depth = (z + shift)·metric_scale`; the depth is then unprojected
//! at that size with that K and splatted into the output camera like sensor depth.

pub mod contract;
pub mod model;
pub mod postprocess;
pub mod runtime;
pub mod source;

pub use contract::{ExportFlavour, Precision};
pub use model::{Device, MogeModel};
pub use runtime::{OrtRuntime, RuntimeInfo, show_ort_log};
pub use source::{InferenceSize, MogeOptions, MogeSource};

/// `num_tokens` for MoGe's resolution level 0..=9: `1200 + level/9 · 2400` (integer part).
pub fn tokens_for_level(level: u32) -> i64 {
    (1200.0 + f64::from(level.min(9)) / 9.0 * 2400.0) as i64
}

#[cfg(test)]
mod tests {
    #[test]
    fn resolution_levels() {
        assert_eq!(super::tokens_for_level(0), 1200);
        assert_eq!(super::tokens_for_level(9), 3600);
        assert_eq!(super::tokens_for_level(4), 2266);
    }
}
