//! [`MogeSource`]: the MoGe-2 [`GeometrySource`]. Batches frames of one size (`--batch`), runs
//! one reused session, and post-processes each output with the frame's calibrated K.

use super::model::{Device, MogeModel};
use super::postprocess::recover_metric_depth;
use super::runtime::OrtRuntime;
use crate::dataset::Frame;
use crate::error::{Error, Result};
use crate::geometry::GeometrySource;
use crate::imageio::{DepthMap, Rgb8, resize_rgb};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// Settings of MoGe inference.
#[derive(Clone, Debug)]
pub struct MogeOptions {
    pub model: PathBuf,
    pub ort_lib: Option<PathBuf>,
    pub device: Device,
    /// `num_tokens` fed to the model.
    pub num_tokens: i64,
    /// Frames per inference run (of one size).
    pub batch: usize,
    /// ONNX Runtime intra-op threads (0 = its default).
    pub intra_threads: usize,
    /// Flying-pixel filter: drop pixels whose 3×3 max/min depth ratio exceeds 1 + R.
    pub edge_rtol: Option<f64>,
}

/// MoGe-2 geometry for frames.
pub struct MogeSource {
    model: Mutex<MogeModel>,
    opts: MogeOptions,
    model_sha256: String,
    pub runtime: OrtRuntime,
}

impl MogeSource {
    /// Loads the runtime and the model (checking its contract).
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
        Ok(MogeSource {
            model: Mutex::new(model),
            opts,
            model_sha256,
            runtime,
        })
    }

    /// Runs the model on images at their own sizes, batching consecutive same-size images, and
    /// returns metric depth with each frame's K scaled to the image size.
    pub fn depth_for_images(
        &self,
        items: &[(&Frame, Rgb8)],
    ) -> Result<Vec<(DepthMap, Option<f64>)>> {
        let mut out = Vec::with_capacity(items.len());
        let mut start = 0;
        while start < items.len() {
            let size = (items[start].1.width, items[start].1.height);
            let mut end = start + 1;
            while end < items.len()
                && end - start < self.opts.batch
                && (items[end].1.width, items[end].1.height) == size
            {
                end += 1;
            }
            let images: Vec<&Rgb8> = items[start..end].iter().map(|(_, img)| img).collect();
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
            for ((frame, img), raw) in items[start..end].iter().zip(raws) {
                let k = frame
                    .k
                    .scaled(frame.width, frame.height, img.width, img.height);
                let rec = recover_metric_depth(&raw, &k, self.opts.edge_rtol);
                out.push((rec.depth, rec.shift));
            }
            start = end;
        }
        Ok(out)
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
            "num_tokens": self.opts.num_tokens,
            "edge_rtol": self.opts.edge_rtol,
        })
    }

    fn check_frame(&self, _frame: &Frame) -> Result<()> {
        Ok(())
    }

    fn batch_size(&self) -> usize {
        self.opts.batch
    }

    fn metric_depth_batch(
        &self,
        items: &[(&Frame, &Rgb8)],
        out_size: (u32, u32),
    ) -> Result<Vec<DepthMap>> {
        let resized: Vec<(&Frame, Rgb8)> = items
            .iter()
            .map(|(f, img)| (*f, resize_rgb(img, out_size.0, out_size.1)))
            .collect();
        Ok(self
            .depth_for_images(&resized)?
            .into_iter()
            .map(|(d, _)| d)
            .collect())
    }
}
