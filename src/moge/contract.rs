//! The MoGe-2 export flavours that load, detected from a model's input and output metadata.
//!
//! Every flavour computes microsoft/MoGe `MoGeModel.forward`: input `image` `[B,3,H,W]` RGB in
//! [0, 1], outputs `points` `[B,H,W,3]`, `mask` `[B,H,W]`, `metric_scale` `[B]` (`normal`
//! optional and unused). They differ in four independent ways:
//!
//! - **input size**: dynamic H×W (the official exports), or fixed H0×W0 (exports made for
//!   TensorRT, e.g. `[1,3,388,518]`); a fixed export gets every frame resized to W0×H0;
//! - **batch axis**: dynamic, or fixed at 1 (frames then run one at a time);
//! - **`num_tokens`**: an i64 scalar input, or absent (the token count is fixed by the export);
//! - **precision**: each of `image`, `points`, `mask`, `metric_scale` float32 or float16
//!   (float16 is converted at the boundary; post-processing is always f32/f64).
//!
//! Anything else (another rank, 1 channel, a fixed batch above 1, only one of H and W fixed, an
//! input viewbank does not feed, another element type) is refused with the contract in the
//! message.

use crate::error::{Error, Result};
use ort::value::{TensorElementType, ValueType};
use std::path::Path;

/// What the refusal messages say is expected.
pub const CONTRACT: &str = "expected a MoGe-2 ONNX export: inputs image f32|f16[B,3,H,W] (B dynamic or 1; H and W both dynamic or both fixed) and optionally num_tokens i64[] -> outputs points [B,H,W,3], mask [B,H,W], metric_scale [B] (each f32 or f16; normal optional)";

/// Element type of one tensor at the model's boundary.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// float32.
    F32,
    /// float16 (converted to and from f32 at the boundary).
    F16,
}

impl Precision {
    fn from_element(ty: TensorElementType) -> Option<Precision> {
        match ty {
            TensorElementType::Float32 => Some(Precision::F32),
            TensorElementType::Float16 => Some(Precision::F16),
            _ => None,
        }
    }

    /// `fp32` or `fp16`.
    pub fn label(self) -> &'static str {
        match self {
            Precision::F32 => "fp32",
            Precision::F16 => "fp16",
        }
    }
}

/// Precision of each tensor viewbank exchanges with the model.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub struct Precisions {
    /// Of the `image` input.
    pub image: Precision,
    /// Of the `points` output.
    pub points: Precision,
    /// Of the `mask` output.
    pub mask: Precision,
    /// Of the `metric_scale` output.
    pub metric_scale: Precision,
}

impl Precisions {
    /// `fp32` / `fp16` when all four agree, else each named (`image fp16, points fp32, ...`).
    pub fn label(&self) -> String {
        let all = [self.image, self.points, self.mask, self.metric_scale];
        if all.iter().all(|p| *p == all[0]) {
            all[0].label().to_string()
        } else {
            format!(
                "image {}, points {}, mask {}, metric_scale {}",
                self.image.label(),
                self.points.label(),
                self.mask.label(),
                self.metric_scale.label()
            )
        }
    }
}

/// The flavour of a MoGe-2 export, from its metadata.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ExportFlavour {
    /// Fixed input `(width, height)` in pixels, `None` when H and W are dynamic.
    pub fixed_size: Option<(u32, u32)>,
    /// The batch axis is fixed at 1 (frames run one at a time).
    pub fixed_batch: bool,
    /// The export has a `num_tokens` input (else the token count is fixed by the export).
    pub has_num_tokens: bool,
    /// Precision of each exchanged tensor (float16 is converted at the boundary).
    pub precision: Precisions,
}

/// A name and type from a session's inputs or outputs.
pub type Slot = (String, ValueType);

/// `Float32[-1, 3, -1, -1]`.
pub fn describe(t: &ValueType) -> String {
    match t {
        ValueType::Tensor { ty, shape, .. } => format!("{ty:?}{:?}", &shape[..]),
        other => format!("{other:?}"),
    }
}

fn list(v: &[Slot]) -> String {
    v.iter()
        .map(|(n, t)| format!("{n}: {}", describe(t)))
        .collect::<Vec<_>>()
        .join(", ")
}

fn find<'a>(v: &'a [Slot], name: &str) -> Option<&'a ValueType> {
    v.iter().find(|(n, _)| n == name).map(|(_, t)| t)
}

fn model_err(path: &Path, msg: String) -> Error {
    Error::Model {
        msg,
        path: path.to_path_buf(),
    }
}

impl ExportFlavour {
    /// Checks a model's inputs and outputs against the MoGe-2 contract and returns its flavour.
    ///
    /// # Error order
    /// Not MoGe at all (no `image`, or neither `points` nor `mask`); no `metric_scale` (not
    /// metric); a missing output; an input viewbank does not feed; then `image`, `num_tokens`
    /// and the outputs' types and shapes, in that order.
    pub fn detect(path: &Path, inputs: &[Slot], outputs: &[Slot]) -> Result<ExportFlavour> {
        let refuse = |msg: String| Err(model_err(path, msg));
        if find(inputs, "image").is_none()
            || (find(outputs, "points").is_none() && find(outputs, "mask").is_none())
        {
            return refuse(format!(
                "not a MoGe model (inputs: {}; outputs: {}); {CONTRACT}",
                list(inputs),
                list(outputs)
            ));
        }
        if find(outputs, "metric_scale").is_none() && find(outputs, "points").is_some() {
            return refuse(format!(
                "model has no `metric_scale` output (outputs: {}): its geometry is affine-invariant, not metric (MoGe-1 or a relative-depth model), so views cannot be reprojected with calibrated extrinsics; use a MoGe-2 model such as moge-2-vitl-normal",
                list(outputs)
            ));
        }
        for n in ["points", "mask", "metric_scale"] {
            if find(outputs, n).is_none() {
                return refuse(format!(
                    "model lacks output `{n}` (outputs: {}); {CONTRACT}",
                    list(outputs)
                ));
            }
        }
        if let Some((n, _)) = inputs
            .iter()
            .find(|(n, _)| n != "image" && n != "num_tokens")
        {
            return refuse(format!(
                "model has an input `{n}` that viewbank does not feed (inputs: {}); {CONTRACT}",
                list(inputs)
            ));
        }
        let image = image_input(path, find(inputs, "image"))?;
        let has_num_tokens = match find(inputs, "num_tokens") {
            None => false,
            Some(ValueType::Tensor { ty, shape, .. })
                if *ty == TensorElementType::Int64 && shape.is_empty() =>
            {
                true
            }
            Some(other) => {
                return refuse(format!("`num_tokens` is {}, {CONTRACT}", describe(other)));
            }
        };
        let output = |n: &str, rank: usize| -> Result<Precision> {
            match find(outputs, n) {
                Some(ValueType::Tensor { ty, shape, .. }) if shape.len() == rank => {
                    Precision::from_element(*ty).ok_or(())
                }
                _ => Err(()),
            }
            .map_err(|()| {
                let got = find(outputs, n).map(describe).unwrap_or_default();
                model_err(path, format!("`{n}` is {got}, {CONTRACT}"))
            })
        };
        let precision = Precisions {
            image: image.precision,
            points: output("points", 4)?,
            mask: output("mask", 3)?,
            metric_scale: output("metric_scale", 1)?,
        };
        Ok(ExportFlavour {
            fixed_size: image.fixed_size,
            fixed_batch: image.fixed_batch,
            has_num_tokens,
            precision,
        })
    }

    /// Frames one run may hold: 1 for a fixed batch axis, else `wanted`.
    pub fn batch_limit(&self, wanted: usize) -> usize {
        if self.fixed_batch { 1 } else { wanted }
    }
}

/// What the `image` input says about the flavour.
struct ImageInput {
    precision: Precision,
    /// Fixed (W, H).
    fixed_size: Option<(u32, u32)>,
    fixed_batch: bool,
}

/// `image`: rank 4, f32 or f16, batch -1 or 1, channels -1 or 3, H and W both -1 or both fixed.
fn image_input(path: &Path, image: Option<&ValueType>) -> Result<ImageInput> {
    let got = image.map(describe).unwrap_or_default();
    let refuse = |why: &str| -> Result<ImageInput> {
        Err(model_err(
            path,
            format!("`image` is {got}: {why}; {CONTRACT}"),
        ))
    };
    let Some(ValueType::Tensor { ty, shape, .. }) = image else {
        return refuse("not a tensor");
    };
    let Some(precision) = Precision::from_element(*ty) else {
        return refuse("element type must be float32 or float16");
    };
    if shape.len() != 4 {
        return refuse("rank must be 4 (B, 3, H, W)");
    }
    let (b, c, h, w) = (shape[0], shape[1], shape[2], shape[3]);
    if !(c == -1 || c == 3) {
        return refuse("axis 1 must hold the 3 RGB channels");
    }
    let fixed_batch = match b {
        -1 => false,
        1 => true,
        _ => return refuse("a fixed batch axis must be 1 (frames then run one at a time)"),
    };
    let fixed_size = match (h, w) {
        (-1, -1) => None,
        (h, w) if h > 0 && w > 0 && h <= i64::from(u32::MAX) && w <= i64::from(u32::MAX) => {
            Some((w as u32, h as u32))
        }
        _ => return refuse("H and W must be both dynamic or both fixed"),
    };
    Ok(ImageInput {
        precision,
        fixed_size,
        fixed_batch,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use ort::value::{Shape, SymbolicDimensions};

    fn t(ty: TensorElementType, dims: &[i64]) -> ValueType {
        ValueType::Tensor {
            ty,
            shape: Shape::new(dims.iter().copied()),
            dimension_symbols: SymbolicDimensions::empty(dims.len()),
        }
    }

    const F: TensorElementType = TensorElementType::Float32;
    const H: TensorElementType = TensorElementType::Float16;

    fn slots(v: &[(&str, ValueType)]) -> Vec<Slot> {
        v.iter().map(|(n, t)| (n.to_string(), t.clone())).collect()
    }

    fn outputs(ty: TensorElementType) -> Vec<Slot> {
        slots(&[
            ("points", t(ty, &[-1, -1, -1, 3])),
            ("normal", t(ty, &[-1, -1, -1, 3])),
            ("mask", t(ty, &[-1, -1, -1])),
            ("metric_scale", t(ty, &[-1])),
        ])
    }

    fn detect(inputs: &[(&str, ValueType)], out: &[Slot]) -> Result<ExportFlavour> {
        ExportFlavour::detect(Path::new("m.onnx"), &slots(inputs), out)
    }

    #[test]
    fn official_dynamic_export() {
        let f = detect(
            &[
                ("image", t(F, &[-1, 3, -1, -1])),
                ("num_tokens", t(TensorElementType::Int64, &[])),
            ],
            &outputs(F),
        )
        .unwrap();
        assert_eq!(f.fixed_size, None);
        assert!(!f.fixed_batch && f.has_num_tokens);
        assert_eq!(f.precision.label(), "fp32");
        assert_eq!(f.batch_limit(8), 8);
    }

    #[test]
    fn fixed_shape_export_without_num_tokens() {
        let f = detect(&[("image", t(F, &[1, 3, 388, 518]))], &outputs(F)).unwrap();
        assert_eq!(f.fixed_size, Some((518, 388)));
        assert!(f.fixed_batch && !f.has_num_tokens);
        assert_eq!(f.batch_limit(8), 1);
    }

    #[test]
    fn fp16_and_mixed_precision() {
        let f = detect(&[("image", t(H, &[-1, 3, -1, -1]))], &outputs(H)).unwrap();
        assert_eq!(f.precision.label(), "fp16");
        let mut out = outputs(H);
        out[3] = ("metric_scale".into(), t(F, &[-1]));
        let f = detect(&[("image", t(H, &[-1, 3, -1, -1]))], &out).unwrap();
        assert_eq!(
            f.precision.label(),
            "image fp16, points fp16, mask fp16, metric_scale fp32"
        );
    }

    #[test]
    fn other_shapes_and_types_are_refused_naming_the_contract() {
        let cases: Vec<(Vec<(&str, ValueType)>, &str)> = vec![
            (
                vec![("image", t(F, &[-1, 3, 388, -1]))],
                "both dynamic or both fixed",
            ),
            (
                vec![("image", t(F, &[4, 3, 388, 518]))],
                "fixed batch axis must be 1",
            ),
            (vec![("image", t(F, &[-1, 1, -1, -1]))], "3 RGB channels"),
            (vec![("image", t(F, &[-1, -1, -1]))], "rank must be 4"),
            (
                vec![("image", t(TensorElementType::Uint8, &[-1, 3, -1, -1]))],
                "float32 or float16",
            ),
            (
                vec![("image", t(F, &[-1, 3, -1, -1])), ("num_tokens", t(F, &[]))],
                "`num_tokens` is Float32[]",
            ),
            (
                vec![
                    ("image", t(F, &[-1, 3, -1, -1])),
                    ("aspect_ratio", t(F, &[])),
                ],
                "input `aspect_ratio` that viewbank does not feed",
            ),
        ];
        for (inputs, want) in cases {
            let e = detect(&inputs, &outputs(F)).unwrap_err().to_string();
            assert!(e.contains(want) && e.contains(CONTRACT), "{want}: {e}");
        }
        let mut out = outputs(F);
        out[2] = ("mask".into(), t(TensorElementType::Int64, &[-1, -1, -1]));
        let e = detect(&[("image", t(F, &[-1, 3, -1, -1]))], &out)
            .unwrap_err()
            .to_string();
        assert!(e.contains("`mask` is Int64"), "{e}");
    }
}
