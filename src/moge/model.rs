//! A MoGe-2 ONNX session: contract check at load, batched inference.

use super::runtime::OrtRuntime;
use crate::error::{Error, Result};
use crate::imageio::Rgb8;
use ort::session::Session;
use ort::value::{TensorElementType, ValueType};
use std::path::{Path, PathBuf};

/// Where inference runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Device {
    Cpu,
    /// CUDA device N (through the `onnxruntime-gpu` wheel's CUDA execution provider).
    Cuda(i32),
}

impl Device {
    /// Parses `cpu`, `cuda` or `cuda:N`.
    pub fn parse(s: &str) -> std::result::Result<Device, String> {
        match s {
            "cpu" => Ok(Device::Cpu),
            "cuda" => Ok(Device::Cuda(0)),
            _ => s
                .strip_prefix("cuda:")
                .and_then(|n| n.parse::<i32>().ok())
                .filter(|n| *n >= 0)
                .map(Device::Cuda)
                .ok_or_else(|| format!("--device must be cpu, cuda or cuda:N, got `{s}`")),
        }
    }
}

/// Raw outputs of one image.
#[derive(Clone, Debug)]
pub struct RawOutput {
    pub width: u32,
    pub height: u32,
    /// `[H, W, 3]` row-major.
    pub points: Vec<f32>,
    /// `[H, W]` probabilities.
    pub mask: Vec<f32>,
    pub metric_scale: f32,
}

/// A loaded MoGe-2 model.
pub struct MogeModel {
    session: Session,
    pub path: PathBuf,
}

fn model_err(path: &Path, msg: impl Into<String>) -> Error {
    Error::Model {
        msg: msg.into(),
        path: path.to_path_buf(),
    }
}

fn describe(t: &ValueType) -> String {
    match t {
        ValueType::Tensor { ty, shape, .. } => format!("{ty:?}{:?}", &shape[..]),
        other => format!("{other:?}"),
    }
}

impl MogeModel {
    /// Loads `path` on `device` with `intra_threads` ONNX Runtime threads (0 = its default) and
    /// checks it against the MoGe-2 contract.
    pub fn load(
        rt: &OrtRuntime,
        path: &Path,
        device: Device,
        intra_threads: usize,
    ) -> Result<MogeModel> {
        if !path.is_file() {
            return Err(model_err(path, "model file not found"));
        }
        let mut builder = Session::builder(&rt.env)
            .map_err(|e| model_err(path, format!("cannot create a session ({e})")))?;
        if intra_threads > 0 {
            builder = builder
                .with_intra_threads(intra_threads)
                .map_err(|e| model_err(path, format!("cannot set threads ({e})")))?;
        }
        if let Device::Cuda(id) = device {
            let has_cuda = rt
                .info
                .providers
                .iter()
                .any(|(n, ok)| n == "CUDAExecutionProvider" && *ok);
            if !has_cuda {
                return Err(Error::Device {
                    msg: format!(
                        "--device cuda:{id} requested, but the ONNX Runtime at {} has no CUDA execution provider (it has: {}); install the GPU wheel with `.venv/bin/pip install onnxruntime-gpu==1.31.1` on a CUDA machine and point --ort-lib at its libonnxruntime.so",
                        rt.info.library.display(),
                        rt.info
                            .providers
                            .iter()
                            .filter(|(_, ok)| *ok)
                            .map(|(n, _)| n.as_str())
                            .collect::<Vec<_>>()
                            .join(", ")
                    ),
                });
            }
            builder = builder
                .with_execution_providers([ort::ep::CUDA::default()
                    .with_device_id(id)
                    .build()
                    .error_on_failure()])
                .map_err(|e| Error::Device {
                    msg: format!("cannot use CUDA device {id}: {e}"),
                })?;
        }
        let session = builder
            .commit_from_file(path)
            .map_err(|e| model_err(path, format!("cannot load model ({e})")))?;
        let model = MogeModel {
            session,
            path: path.to_path_buf(),
        };
        model.check_contract()?;
        Ok(model)
    }

    /// Inputs `image` (f32, rank 4) and `num_tokens` (i64 scalar); outputs `points`, `mask`,
    /// `metric_scale` (f32), `normal` optional.
    fn check_contract(&self) -> Result<()> {
        let path = &self.path;
        let inputs: Vec<(String, ValueType)> = self
            .session
            .inputs()
            .iter()
            .map(|o| (o.name().to_string(), o.dtype().clone()))
            .collect();
        let outputs: Vec<(String, ValueType)> = self
            .session
            .outputs()
            .iter()
            .map(|o| (o.name().to_string(), o.dtype().clone()))
            .collect();
        let names = |v: &[(String, ValueType)]| {
            v.iter()
                .map(|(n, t)| format!("{n}: {}", describe(t)))
                .collect::<Vec<_>>()
                .join(", ")
        };
        let has = |v: &[(String, ValueType)], n: &str| {
            v.iter().find(|(m, _)| m == n).map(|(_, t)| t.clone())
        };
        let contract = "expected a MoGe-2 ONNX export: inputs image f32[B,3,H,W], num_tokens i64[] -> outputs points f32[B,H,W,3], mask f32[B,H,W], metric_scale f32[B] (normal optional)";
        if has(&inputs, "image").is_none()
            || (has(&outputs, "points").is_none() && has(&outputs, "mask").is_none())
        {
            return Err(model_err(
                path,
                format!(
                    "not a MoGe model (inputs: {}; outputs: {}); {contract}",
                    names(&inputs),
                    names(&outputs)
                ),
            ));
        }
        if has(&outputs, "metric_scale").is_none() && has(&outputs, "points").is_some() {
            return Err(model_err(
                path,
                format!(
                    "model has no `metric_scale` output (outputs: {}): its geometry is affine-invariant, not metric (MoGe-1 or a relative-depth model), so views cannot be reprojected with calibrated extrinsics; use a MoGe-2 model such as moge-2-vitl-normal",
                    names(&outputs)
                ),
            ));
        }
        for n in ["points", "mask", "metric_scale"] {
            if has(&outputs, n).is_none() {
                return Err(model_err(
                    path,
                    format!(
                        "model lacks output `{n}` (outputs: {}); {contract}",
                        names(&outputs)
                    ),
                ));
            }
        }
        if has(&inputs, "num_tokens").is_none() {
            return Err(model_err(
                path,
                format!(
                    "model lacks input `num_tokens` (inputs: {}); {contract}",
                    names(&inputs)
                ),
            ));
        }
        let check = |v: &[(String, ValueType)],
                     n: &str,
                     ty: TensorElementType,
                     rank: Option<usize>|
         -> Result<()> {
            match has(v, n) {
                Some(ValueType::Tensor { ty: t, shape, .. })
                    if t == ty && rank.is_none_or(|r| shape.len() == r) =>
                {
                    Ok(())
                }
                Some(other) => Err(model_err(
                    path,
                    format!("`{n}` is {}, {contract}", describe(&other)),
                )),
                None => Ok(()),
            }
        };
        check(&inputs, "image", TensorElementType::Float32, Some(4))?;
        check(&inputs, "num_tokens", TensorElementType::Int64, Some(0))?;
        check(&outputs, "points", TensorElementType::Float32, Some(4))?;
        check(&outputs, "mask", TensorElementType::Float32, Some(3))?;
        check(
            &outputs,
            "metric_scale",
            TensorElementType::Float32,
            Some(1),
        )?;
        Ok(())
    }

    /// Runs one batch of same-size images (RGB u8 → f32 in [0, 1], NCHW).
    pub fn infer(&mut self, images: &[&Rgb8], num_tokens: i64) -> Result<Vec<RawOutput>> {
        let Some(first) = images.first() else {
            return Ok(Vec::new());
        };
        let (w, h) = (first.width as usize, first.height as usize);
        let b = images.len();
        let mut input = ndarray::Array4::<f32>::zeros((b, 3, h, w));
        for (bi, img) in images.iter().enumerate() {
            if (img.width as usize, img.height as usize) != (w, h) {
                return Err(model_err(&self.path, "internal: batch of mixed sizes"));
            }
            for c in 0..3 {
                let mut plane = input.slice_mut(ndarray::s![bi, c, .., ..]);
                for (i, v) in plane.iter_mut().enumerate() {
                    *v = f32::from(img.data[3 * i + c]) / 255.0;
                }
            }
        }
        let path = self.path.clone();
        let err = |e: ort::Error| model_err(&path, format!("inference failed ({e})"));
        let image_t = ort::value::TensorRef::from_array_view(input.view()).map_err(err)?;
        let tokens_t =
            ort::value::Tensor::<i64>::from_array(((), vec![num_tokens])).map_err(err)?;
        let outputs = self
            .session
            .run(ort::inputs!["image" => image_t, "num_tokens" => tokens_t])
            .map_err(err)?;
        let extract = |name: &str| -> Result<(Vec<usize>, Vec<f32>)> {
            let (shape, data) = outputs[name].try_extract_tensor::<f32>().map_err(err)?;
            Ok((
                shape.iter().map(|&d| d.max(0) as usize).collect(),
                data.to_vec(),
            ))
        };
        let (ps, points) = extract("points")?;
        let (ms, mask) = extract("mask")?;
        let (ss, scale) = extract("metric_scale")?;
        if ps != [b, h, w, 3] || ms != [b, h, w] || ss != [b] {
            return Err(model_err(
                &self.path,
                format!(
                    "output shapes points {ps:?}, mask {ms:?}, metric_scale {ss:?} do not match input [{b}, 3, {h}, {w}]"
                ),
            ));
        }
        let n = h * w;
        Ok((0..b)
            .map(|i| RawOutput {
                width: w as u32,
                height: h as u32,
                points: points[3 * n * i..3 * n * (i + 1)].to_vec(),
                mask: mask[n * i..n * (i + 1)].to_vec(),
                metric_scale: scale[i],
            })
            .collect())
    }
}
