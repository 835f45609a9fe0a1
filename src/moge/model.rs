//! A MoGe-2 ONNX session: flavour detection at load ([`super::contract`]), batched inference
//! with float16 converted at the boundary.

use super::contract::{ExportFlavour, Precision, Slot};
use super::runtime::OrtRuntime;
use crate::error::{Error, Result};
use crate::imageio::Rgb8;
use ort::session::{Session, SessionOutputs};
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
    /// Output width, pixels (the inference size).
    pub width: u32,
    /// Output height, pixels.
    pub height: u32,
    /// `[H, W, 3]` row-major.
    pub points: Vec<f32>,
    /// `[H, W]` probabilities.
    pub mask: Vec<f32>,
    /// Metric scale: metres per unit of `points` (after the shift).
    pub metric_scale: f32,
}

/// A loaded MoGe-2 model.
pub struct MogeModel {
    session: Session,
    flavour: ExportFlavour,
    /// The model file.
    pub path: PathBuf,
}

fn model_err(path: &Path, msg: impl Into<String>) -> Error {
    Error::Model {
        msg: msg.into(),
        path: path.to_path_buf(),
    }
}

impl MogeModel {
    /// Loads `path` on `device` with `intra_threads` ONNX Runtime threads (0 = its default),
    /// checks it against the MoGe-2 contract and detects its flavour.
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
        let flavour = Self::detect_flavour(&session, path)?;
        Ok(MogeModel {
            session,
            flavour,
            path: path.to_path_buf(),
        })
    }

    /// Reads the session's inputs and outputs and detects the export's flavour.
    fn detect_flavour(session: &Session, path: &Path) -> Result<ExportFlavour> {
        let slots = |v: &[ort::value::Outlet]| -> Vec<Slot> {
            v.iter()
                .map(|o| (o.name().to_string(), o.dtype().clone()))
                .collect()
        };
        ExportFlavour::detect(path, &slots(session.inputs()), &slots(session.outputs()))
    }

    /// The export's flavour (input size, batch axis, `num_tokens`, precision).
    pub fn flavour(&self) -> &ExportFlavour {
        &self.flavour
    }

    /// Runs one batch of same-size images (RGB u8 → [0, 1], NCHW, in the export's precision);
    /// `num_tokens` is passed only when the export has that input. The batch must respect the
    /// flavour: at most one image for a fixed batch axis, the export's size for a fixed shape.
    pub fn infer(&mut self, images: &[&Rgb8], num_tokens: i64) -> Result<Vec<RawOutput>> {
        let Some(first) = images.first() else {
            return Ok(Vec::new());
        };
        let (w, h) = (first.width as usize, first.height as usize);
        let b = images.len();
        if images
            .iter()
            .any(|img| (img.width as usize, img.height as usize) != (w, h))
        {
            return Err(Error::Internal("MoGe batch of mixed sizes".into()));
        }
        let f = self.flavour;
        if f.fixed_size
            .is_some_and(|s| s != (first.width, first.height))
            || (f.fixed_batch && b != 1)
        {
            return Err(Error::Internal(format!(
                "MoGe batch of {b} images at {w}x{h} does not fit the export ({f:?})"
            )));
        }
        let path = self.path.clone();
        let err = |e: ort::Error| model_err(&path, format!("inference failed ({e})"));
        let unit: [f32; 256] = std::array::from_fn(|v| v as f32 / 255.0);
        let image_t: ort::session::SessionInputValue<'_> = match f.precision.image {
            Precision::F32 => ort::value::Tensor::from_array(nchw(images, &unit))
                .map_err(err)?
                .into(),
            Precision::F16 => {
                ort::value::Tensor::from_array(nchw(images, &unit.map(half::f16::from_f32)))
                    .map_err(err)?
                    .into()
            }
        };
        let mut inputs = ort::inputs!["image" => image_t];
        if f.has_num_tokens {
            let tokens_t =
                ort::value::Tensor::<i64>::from_array(((), vec![num_tokens])).map_err(err)?;
            inputs.push(("num_tokens".into(), tokens_t.into()));
        }
        let outputs = self.session.run(inputs).map_err(err)?;
        let (ps, points) = extract_f32(&outputs, "points", &self.path)?;
        let (ms, mask) = extract_f32(&outputs, "mask", &self.path)?;
        let (ss, scale) = extract_f32(&outputs, "metric_scale", &self.path)?;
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

/// Same-size images as a `[B, 3, H, W]` array, each byte mapped through `lut`.
fn nchw<T: Copy>(images: &[&Rgb8], lut: &[T; 256]) -> ndarray::Array4<T> {
    let (w, h) = (images[0].width as usize, images[0].height as usize);
    let mut input = ndarray::Array4::<T>::from_elem((images.len(), 3, h, w), lut[0]);
    for (bi, img) in images.iter().enumerate() {
        for c in 0..3 {
            let mut plane = input.slice_mut(ndarray::s![bi, c, .., ..]);
            for (v, px) in plane.iter_mut().zip(img.data.chunks_exact(3)) {
                *v = lut[usize::from(px[c])];
            }
        }
    }
    input
}

/// An output as `(shape, f32 values)`, converting float16.
fn extract_f32(
    outputs: &SessionOutputs<'_>,
    name: &str,
    path: &Path,
) -> Result<(Vec<usize>, Vec<f32>)> {
    let err = |e: String| model_err(path, format!("reading output `{name}` failed ({e})"));
    let value = outputs
        .get(name)
        .ok_or_else(|| err("the run returned no such output".into()))?;
    let f16 = matches!(
        value.dtype(),
        ValueType::Tensor {
            ty: TensorElementType::Float16,
            ..
        }
    );
    let (shape, data) = if f16 {
        let (shape, data) = value
            .try_extract_tensor::<half::f16>()
            .map_err(|e| err(e.to_string()))?;
        (shape, data.iter().map(|x| x.to_f32()).collect())
    } else {
        let (shape, data) = value
            .try_extract_tensor::<f32>()
            .map_err(|e| err(e.to_string()))?;
        (shape, data.to_vec())
    };
    Ok((shape.iter().map(|&d| d.max(0) as usize).collect(), data))
}
