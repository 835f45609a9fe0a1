//! What an RLDS run reads, settled once when the dataset is opened: each camera's image
//! feature and where its calibration comes from (a camera table, step or episode columns),
//! the action, state, instruction and episode-name features.

use super::episode::Episode;
use super::features::{Kind, Spec};
use crate::camera::Intrinsics;
use crate::error::{Error, Result};
use crate::input::calibration::{PoseConvention, pick_column, pose_from_column};
use crate::input::frame::Camera;
use crate::input::lerobot::LeRobotOptions;
use nalgebra::Matrix4;
use std::collections::BTreeMap;
use std::path::Path;

/// The prefix TFDS gives RLDS observations.
pub const OBSERVATION: &str = "steps/observation/";

/// One camera of the run.
pub(super) struct CameraPlan {
    /// Its image feature, e.g. `steps/observation/exterior_image_1_left`.
    pub(super) spec: Spec,
    /// Its name in the bank: the feature's key without `steps/observation/`.
    pub(super) name: String,
    pub(super) width: u32,
    pub(super) height: u32,
    pub(super) table_k: Option<Intrinsics>,
    pub(super) table_pose: Option<Matrix4<f64>>,
    pub(super) k_column: Option<Spec>,
    pub(super) pose_column: Option<Spec>,
}

const CALIBRATION_WAYS: &str = "give it with --calibration cameras.json (keyed by the feature name, with or without steps/observation/), or columns --intrinsics-column [CAMERA=]FEATURE and --pose-column [CAMERA=]FEATURE (a steps/... or episode_metadata/... feature) with --pose-convention, or leave it out by naming the cameras to use with --camera (docs/RLDS.md)";

/// The feature `name` (a key, or an observation's short name) when it is a step image.
pub(super) fn camera_spec<'a>(
    specs: &'a BTreeMap<String, Spec>,
    name: &str,
    path: &Path,
) -> Result<&'a Spec> {
    let spec = specs
        .get(name)
        .or_else(|| specs.get(&format!("{OBSERVATION}{name}")));
    match spec {
        Some(s) if s.per_step && matches!(s.kind, Kind::Image { .. }) => Ok(s),
        Some(s) => Err(Error::Config(format!(
            "--camera {name}: feature `{}` is {}, not a step image",
            s.key,
            s.describe()
        ))),
        None => Err(Error::Config(format!(
            "--camera {name}: the dataset has no such feature; its step images are {}: {}",
            images(specs).join(", "),
            path.display()
        ))),
    }
}

/// Every step image feature.
pub(super) fn images(specs: &BTreeMap<String, Spec>) -> Vec<String> {
    specs
        .values()
        .filter(|s| s.per_step && matches!(s.kind, Kind::Image { .. }))
        .map(|s| s.key.clone())
        .collect()
}

/// A float tensor feature `key` of `want` numbers per item, for `flag`.
fn column(specs: &BTreeMap<String, Spec>, key: &str, want: usize, flag: &str) -> Result<Spec> {
    let s = specs.get(key).ok_or_else(|| {
        Error::Config(format!(
            "{flag} {key}: the dataset has no such feature (name it in full: steps/observation/... or episode_metadata/...)"
        ))
    })?;
    if !s.is_float() || s.numbers_per_item() != Some(want) {
        return Err(Error::Config(format!(
            "{flag} {key}: the feature is {}; expected a float tensor of {want} numbers",
            s.describe()
        )));
    }
    Ok(s.clone())
}

/// The plan of the camera `spec`.
pub(super) fn camera_plan(
    spec: &Spec,
    specs: &BTreeMap<String, Spec>,
    table: &BTreeMap<String, Camera>,
    opts: &LeRobotOptions,
    n_cameras: usize,
) -> Result<CameraPlan> {
    let name = spec
        .key
        .strip_prefix(OBSERVATION)
        .unwrap_or(&spec.key)
        .to_string();
    let (height, width) = match &spec.kind {
        Kind::Image { shape, .. } if shape.len() == 3 && shape[0] > 0 && shape[1] > 0 => {
            (shape[0] as u32, shape[1] as u32)
        }
        _ => {
            return Err(Error::Config(format!(
                "camera `{}` is {}; expected a known [height, width, 3]",
                spec.key,
                spec.describe()
            )));
        }
    };
    let names = [name.as_str(), spec.key.as_str()];
    let k_key = pick_column(
        &opts.intrinsics_columns,
        &names,
        n_cameras,
        "--intrinsics-column",
    )?;
    let pose_key = pick_column(&opts.pose_columns, &names, n_cameras, "--pose-column")?;
    let k_column = k_key
        .map(|k| column(specs, &k, 9, "--intrinsics-column"))
        .transpose()?;
    let conv = opts.pose_convention;
    let pose_column = pose_key
        .map(|k| {
            column(
                specs,
                &k,
                conv.values(),
                &format!("--pose-column ({})", conv.name()),
            )
        })
        .transpose()?;
    let entry = table.get(&spec.key).or_else(|| table.get(&name));
    if let Some(cam) = entry
        && (cam.width, cam.height) != (width, height)
    {
        return Err(Error::Camera {
            camera: name,
            msg: format!(
                "calibrated at {}x{} but the images are {width}x{height}",
                cam.width, cam.height
            ),
            path: opts.calibration.clone().unwrap_or_default(),
        });
    }
    if (k_column.is_none() && entry.is_none()) || (pose_column.is_none() && entry.is_none()) {
        let missing = if k_column.is_none() {
            "intrinsics"
        } else {
            "extrinsics"
        };
        return Err(Error::Config(format!(
            "camera `{name}` has no calibration ({missing}); {CALIBRATION_WAYS}"
        )));
    }
    Ok(CameraPlan {
        spec: spec.clone(),
        name,
        width,
        height,
        table_k: entry.map(|c| c.k),
        table_pose: entry.map(|c| c.cam_from_robot),
        k_column,
        pose_column,
    })
}

/// The values of item `step` of a column (its only item for an episode feature).
fn item(ep: &Episode, spec: &Spec, step: usize) -> std::result::Result<Vec<f64>, String> {
    let v = ep.numbers(spec)?;
    let n = spec.numbers_per_item().unwrap_or(0);
    Ok(if spec.per_step {
        v[step * n..(step + 1) * n].to_vec()
    } else {
        v
    })
}

impl CameraPlan {
    /// K and `cam_from_robot` of the camera at step `step` of `ep`.
    pub(super) fn calibration(
        &self,
        ep: &Episode,
        step: usize,
        convention: PoseConvention,
    ) -> std::result::Result<(Intrinsics, Matrix4<f64>), String> {
        let k = match &self.k_column {
            None => self.table_k.ok_or("no intrinsics")?,
            Some(c) => {
                let v = item(ep, c, step)?;
                let rows: Vec<Vec<f64>> = v.chunks(3).map(<[f64]>::to_vec).collect();
                Intrinsics::from_json(&serde_json::json!(rows))
                    .map_err(|m| format!("`{}`: {m}", c.key))?
            }
        };
        let pose = match &self.pose_column {
            None => self.table_pose.ok_or("no extrinsics")?,
            Some(c) => pose_from_column(&item(ep, c, step)?, convention)
                .map_err(|m| format!("`{}` ({}): {m}", c.key, convention.name()))?,
        };
        Ok((k, pose))
    }
}

/// A per-step float vector feature (`--action-key`, `--state-key`): the key given, or the
/// default when the dataset has it; its numbers per step.
pub(super) fn vector(
    specs: &BTreeMap<String, Spec>,
    given: Option<&str>,
    default: &str,
    flag: &str,
) -> Result<Option<(Spec, usize)>> {
    let key = given.unwrap_or(default);
    let Some(s) = specs.get(key) else {
        return match given {
            None => Ok(None),
            Some(k) => Err(Error::Config(format!(
                "{flag} {k}: the dataset has no such feature"
            ))),
        };
    };
    match (&s.kind, s.numbers_per_item()) {
        (Kind::Tensor { shape, .. }, Some(n))
            if s.per_step && s.is_float() && shape.len() == 1 && n > 0 =>
        {
            Ok(Some((s.clone(), n)))
        }
        _ => Err(Error::Config(format!(
            "{flag} {key}: the feature is {}; expected a float vector per step",
            s.describe()
        ))),
    }
}
