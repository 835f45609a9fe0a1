//! [`MogeSource`]: the MoGe-2 [`GeometrySource`]. Runs the model on each frame at its
//! [`InferenceSize`] (the source size by default — MoGe's cost is set by its token count, not by
//! the image size), batches consecutive frames of one inference size (`--batch`, 1 for a
//! fixed-batch export) through one reused session, and post-processes each output with the
//! frame's calibrated K scaled to that size. The depth is returned at the inference size; the
//! pipeline unprojects it there and splats into the output camera, as for depth files.

use super::contract::ExportFlavour;
use super::model::{Device, MogeModel};
use super::postprocess::recover_metric_depth;
use super::runtime::OrtRuntime;
use crate::error::{Error, Result};
use crate::geometry::GeometrySource;
use crate::imageio::{DepthMap, Rgb8, resize_rgb};
use crate::input::Frame;
use std::borrow::Cow;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// The size (W, H) MoGe runs at for a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum InferenceSize {
    /// The frame's own (source) size.
    Source,
    /// The long side at most N pixels, aspect kept (rounded), never enlarged.
    MaxSide(u32),
    /// The export's fixed input size: every frame is resized to it, so the aspect may change.
    Fixed { width: u32, height: u32 },
}

impl InferenceSize {
    /// The rule for a model of `flavour` with the user's `--model-max-side`: a fixed export's
    /// size (a max side with it is a usage error), else the max side, else the source size.
    pub fn choose(flavour: &ExportFlavour, max_side: Option<u32>) -> Result<InferenceSize> {
        match (flavour.fixed_size, max_side) {
            (Some((w, h)), Some(n)) => Err(Error::Config(format!(
                "--model-max-side {n} cannot apply: the export's input is fixed at {w}x{h}, so every frame runs at that size; drop --model-max-side or use a dynamic-shape export"
            ))),
            (Some((width, height)), None) => Ok(InferenceSize::Fixed { width, height }),
            (None, Some(0)) => Err(Error::Config("--model-max-side must be at least 1".into())),
            (None, Some(n)) => Ok(InferenceSize::MaxSide(n)),
            (None, None) => Ok(InferenceSize::Source),
        }
    }

    /// The inference (W, H) of an image of `width`×`height` pixels.
    pub fn for_image(self, width: u32, height: u32) -> (u32, u32) {
        match self {
            InferenceSize::Source => (width, height),
            InferenceSize::Fixed { width, height } => (width, height),
            InferenceSize::MaxSide(n) => {
                let long = width.max(height);
                if long <= n {
                    return (width, height);
                }
                let side = |s: u32| {
                    ((f64::from(s) * f64::from(n) / f64::from(long)).round() as u32).clamp(1, n)
                };
                (side(width), side(height))
            }
        }
    }

    /// What the bank config records: `source`, `max_side=N` or `WxH` (a fixed export).
    pub fn label(self) -> String {
        match self {
            InferenceSize::Source => "source".into(),
            InferenceSize::MaxSide(n) => format!("max_side={n}"),
            InferenceSize::Fixed { width, height } => format!("{width}x{height}"),
        }
    }
}

/// Settings of MoGe inference.
#[derive(Clone, Debug)]
pub struct MogeOptions {
    /// The ONNX model file.
    pub model: PathBuf,
    /// `--ort-lib`: the libonnxruntime to load (else searched).
    pub ort_lib: Option<PathBuf>,
    /// Execution device (CPU or CUDA).
    pub device: Device,
    /// `num_tokens` fed to the model.
    pub num_tokens: i64,
    /// Frames per inference run (of one size).
    pub batch: usize,
    /// ONNX Runtime intra-op threads (0 = its default).
    pub intra_threads: usize,
    /// Run the model with the long side at most this many pixels (`None`: the source size).
    pub max_side: Option<u32>,
    /// Flying-pixel filter: drop pixels whose 3×3 max/min depth ratio exceeds 1 + R.
    pub edge_rtol: Option<f64>,
}

/// MoGe-2 geometry for frames.
pub struct MogeSource {
    model: Mutex<MogeModel>,
    flavour: ExportFlavour,
    size: InferenceSize,
    opts: MogeOptions,
    model_sha256: String,
    /// The loaded runtime.
    pub runtime: OrtRuntime,
}

impl MogeSource {
    /// Loads the runtime and the model (checking its contract and detecting its flavour) and
    /// settles the inference size.
    pub fn load(opts: MogeOptions) -> Result<MogeSource> {
        if opts.batch == 0 {
            return Err(Error::Config("--batch must be at least 1".into()));
        }
        if opts.num_tokens <= 0 {
            return Err(Error::Config(format!(
                "--num-tokens must be positive, got {}",
                opts.num_tokens
            )));
        }
        if let Some(r) = opts.edge_rtol
            && !(r.is_finite() && r > 0.0)
        {
            return Err(Error::Config(format!(
                "--edge-rtol must be a positive number, got {r}"
            )));
        }
        if !opts.model.is_file() {
            return Err(Error::Model {
                msg: "model file not found".into(),
                path: opts.model.clone(),
            });
        }
        let runtime = OrtRuntime::get(opts.ort_lib.as_deref())?;
        let model_sha256 = crate::bank::index::file_sha256(&opts.model)?;
        let model = MogeModel::load(&runtime, &opts.model, opts.device, opts.intra_threads)?;
        let flavour = *model.flavour();
        let size = InferenceSize::choose(&flavour, opts.max_side)?;
        Ok(MogeSource {
            model: Mutex::new(model),
            flavour,
            size,
            opts,
            model_sha256,
            runtime,
        })
    }

    /// Runs the model on each `(frame, image)` at the image's inference size (the image stands
    /// for the frame: its K is scaled from the camera's size), batching consecutive images of
    /// one inference size, and returns metric depth at that size with the solved shift.
    pub fn depth_for_images(
        &self,
        items: &[(&Frame, &Rgb8)],
    ) -> Result<Vec<(DepthMap, Option<f64>)>> {
        let sized: Vec<Cow<'_, Rgb8>> = items
            .iter()
            .map(|(_, img)| {
                let (w, h) = self.size.for_image(img.width, img.height);
                if (w, h) == (img.width, img.height) {
                    Cow::Borrowed(*img)
                } else {
                    Cow::Owned(resize_rgb(img, w, h))
                }
            })
            .collect();
        let batch = self.flavour.batch_limit(self.opts.batch);
        let mut out = Vec::with_capacity(items.len());
        let mut start = 0;
        while start < items.len() {
            let size = (sized[start].width, sized[start].height);
            let mut end = start + 1;
            while end < items.len()
                && end - start < batch
                && (sized[end].width, sized[end].height) == size
            {
                end += 1;
            }
            let images: Vec<&Rgb8> = sized[start..end].iter().map(|c| c.as_ref()).collect();
            let raws = {
                let mut model = self.model.lock().unwrap_or_else(|p| p.into_inner());
                model
                    .infer(&images, self.opts.num_tokens)
                    .map_err(|e| match e {
                        Error::Model { msg, .. } => Error::Geometry {
                            frame_id: items[start].0.id.clone(),
                            msg,
                        },
                        other => other,
                    })?
            };
            for ((frame, _), raw) in items[start..end].iter().zip(raws) {
                let k = frame
                    .k
                    .scaled(frame.width, frame.height, raw.width, raw.height);
                let rec = recover_metric_depth(&raw, &k, self.opts.edge_rtol);
                out.push((rec.depth, rec.shift));
            }
            start = end;
        }
        Ok(out)
    }

    /// The export's flavour.
    pub fn flavour(&self) -> &ExportFlavour {
        &self.flavour
    }

    /// The inference size rule in use.
    pub fn inference_size(&self) -> InferenceSize {
        self.size
    }

    /// The model file.
    pub fn model_path(&self) -> &Path {
        &self.opts.model
    }
}

impl GeometrySource for MogeSource {
    fn describe(&self) -> serde_json::Value {
        serde_json::json!({
            "source": "moge",
            "model_sha256": self.model_sha256,
            "num_tokens": self.flavour.has_num_tokens.then_some(self.opts.num_tokens),
            "edge_rtol": self.opts.edge_rtol,
            "inference_size": self.size.label(),
        })
    }

    fn check_frame(&self, _frame: &Frame) -> Result<()> {
        Ok(())
    }

    /// `--batch`, or 1 for a fixed-batch export (so frames reach the renderers one by one).
    fn batch_size(&self) -> usize {
        self.flavour.batch_limit(self.opts.batch)
    }

    /// Depth at each frame's inference size (not `out_size`): the pipeline unprojects it with
    /// K scaled to that size and splats into the output camera.
    fn metric_depth_batch(
        &self,
        items: &[(&Frame, &Rgb8)],
        _out_size: (u32, u32),
    ) -> Result<Vec<DepthMap>> {
        Ok(self
            .depth_for_images(items)?
            .into_iter()
            .map(|(d, _)| d)
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::moge::contract::{Precision, Precisions};

    fn flavour(fixed_size: Option<(u32, u32)>) -> ExportFlavour {
        let p = Precision::F32;
        ExportFlavour {
            fixed_size,
            fixed_batch: fixed_size.is_some(),
            has_num_tokens: fixed_size.is_none(),
            precision: Precisions {
                image: p,
                points: p,
                mask: p,
                metric_scale: p,
            },
        }
    }

    #[test]
    fn max_side_keeps_the_aspect_and_never_enlarges() {
        let s = InferenceSize::MaxSide(518);
        assert_eq!(s.for_image(1920, 1080), (518, 291));
        assert_eq!(s.for_image(1080, 1920), (291, 518));
        assert_eq!(s.for_image(640, 480), (518, 389));
        assert_eq!(s.for_image(400, 300), (400, 300));
        assert_eq!(InferenceSize::MaxSide(2).for_image(1000, 10), (2, 1));
        assert_eq!(InferenceSize::Source.for_image(96, 72), (96, 72));
        let fixed = InferenceSize::Fixed {
            width: 518,
            height: 388,
        };
        assert_eq!(fixed.for_image(96, 72), (518, 388));
        assert_eq!(fixed.for_image(4000, 100), (518, 388));
    }

    #[test]
    fn the_rule_comes_from_the_export_and_the_flag() {
        let dynamic = flavour(None);
        assert_eq!(
            InferenceSize::choose(&dynamic, None).unwrap(),
            InferenceSize::Source
        );
        assert_eq!(
            InferenceSize::choose(&dynamic, Some(64)).unwrap().label(),
            "max_side=64"
        );
        assert!(InferenceSize::choose(&dynamic, Some(0)).is_err());
        let fixed = flavour(Some((518, 388)));
        assert_eq!(
            InferenceSize::choose(&fixed, None).unwrap().label(),
            "518x388"
        );
        let e = InferenceSize::choose(&fixed, Some(256)).unwrap_err();
        assert!(
            e.is_usage() && e.to_string().contains("fixed at 518x388"),
            "{e}"
        );
    }
}
