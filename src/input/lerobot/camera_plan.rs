//! Where each camera's calibration comes from (a camera table, per-frame columns, or both),
//! settled once when the dataset is opened, and a frame's K and `cam_from_robot` from it.

use super::info::{Feature, Info};
use super::rows::RowData;
use super::{LeRobotOptions, Opened};
use crate::camera::Intrinsics;
use crate::error::{Error, Result};
use crate::input::calibration::{pick_column, pose_from_column};
use crate::input::frame::Camera;
use nalgebra::Matrix4;
use std::collections::BTreeMap;

/// What the calibration of one camera comes from.
pub(super) struct CameraPlan {
    pub(super) key: String,
    pub(super) feature: Feature,
    pub(super) width: u32,
    pub(super) height: u32,
    /// K from the table, already at the video size.
    pub(super) table_k: Option<Intrinsics>,
    pub(super) table_pose: Option<Matrix4<f64>>,
    pub(super) k_column: Option<String>,
    pub(super) pose_column: Option<String>,
    /// Scale per axis of column K to the video size.
    pub(super) k_scale: Option<((u32, u32), (u32, u32))>,
    /// The camera's depth feature (`--depth-key`), if any.
    pub(super) depth: Option<super::depth::DepthPlan>,
}

const CALIBRATION_WAYS: &str = "give it one of three ways: --calibration cameras.json (viewbank's camera table keyed by the camera key), or per-frame columns --intrinsics-column [CAMERA=]COLUMN with --pose-column [CAMERA=]COLUMN and --pose-convention robot_from_cam|cam_from_robot|droid-xyz-euler (docs/LEROBOT.md)";

pub(super) fn camera_plan(
    key: &str,
    info: &Info,
    table: &BTreeMap<String, Camera>,
    opts: &LeRobotOptions,
) -> Result<CameraPlan> {
    let feature = info.features[key].clone();
    let (width, height) = feature.image_size().ok_or_else(|| Error::Dataset {
        msg: format!(
            "feature `{key}` has shape {:?}; expected [height, width, 3]",
            feature.shape
        ),
        path: info.path.clone(),
    })?;
    let n = opts.cameras.len().max(1);
    let k_column = pick_column(&opts.intrinsics_columns, &[key], n, "--intrinsics-column")?;
    let pose_column = pick_column(&opts.pose_columns, &[key], n, "--pose-column")?;
    for (col, want, what) in [
        (&k_column, 9usize, "3×3 intrinsics"),
        (
            &pose_column,
            opts.pose_convention.values(),
            opts.pose_convention.name(),
        ),
    ] {
        if let Some(c) = col {
            info.feature(
                c,
                &format!("a numeric column of {want} values ({what})"),
                |f| f.len() == want && f.dtype.starts_with("float"),
            )?;
        }
    }
    let video = (width, height);
    let entry = table.get(key);
    if let (Some(cal), Some(cam)) = (opts.calibration_size, entry)
        && cal != (cam.width, cam.height)
    {
        return Err(Error::Config(format!(
            "camera `{key}`: --calibration-size {}x{} but the calibration table says {}x{}",
            cal.0, cal.1, cam.width, cam.height
        )));
    }
    let table_k = match entry {
        Some(cam) if (cam.width, cam.height) == video => Some(cam.k),
        Some(cam) if opts.calibration_size.is_some() => {
            Some(cam.k.scaled(cam.width, cam.height, width, height))
        }
        Some(cam) => {
            return Err(Error::Camera {
                camera: key.to_string(),
                msg: format!(
                    "calibrated at {}x{} but the video is {width}x{height}; pass --calibration-size {}x{} to rescale K",
                    cam.width, cam.height, cam.width, cam.height
                ),
                path: opts.calibration.clone().unwrap_or_default(),
            });
        }
        None => None,
    };
    if (k_column.is_none() && table_k.is_none()) || (pose_column.is_none() && entry.is_none()) {
        let missing = if k_column.is_none() && table_k.is_none() {
            "intrinsics"
        } else {
            "extrinsics"
        };
        return Err(Error::Config(format!(
            "camera `{key}` has no calibration ({missing}); {CALIBRATION_WAYS}"
        )));
    }
    let k_scale = opts
        .calibration_size
        .filter(|&c| c != video)
        .map(|c| (c, video));
    Ok(CameraPlan {
        key: key.to_string(),
        feature,
        width,
        height,
        table_k,
        table_pose: entry.map(|c| c.cam_from_robot),
        k_column,
        pose_column,
        k_scale,
        depth: None,
    })
}

impl Opened {
    pub(super) fn calibration(
        &self,
        cam: &CameraPlan,
        row: &RowData,
    ) -> std::result::Result<(Intrinsics, Matrix4<f64>), String> {
        let k = match &cam.k_column {
            None => cam.table_k.ok_or("no intrinsics")?,
            Some(c) => {
                let v = &row.calib[c];
                let rows: Vec<Vec<f64>> = v.chunks(3).map(<[f64]>::to_vec).collect();
                let k = Intrinsics::from_json(&serde_json::json!(rows))
                    .map_err(|m| format!("`{c}`: {m}"))?;
                match cam.k_scale {
                    Some(((w0, h0), (w1, h1))) => k.scaled(w0, h0, w1, h1),
                    None => k,
                }
            }
        };
        let pose = match &cam.pose_column {
            None => cam.table_pose.ok_or("no extrinsics")?,
            Some(c) => pose_from_column(&row.calib[c], self.opts.pose_convention)
                .map_err(|m| format!("`{c}` ({}): {m}", self.opts.pose_convention.name()))?,
        };
        let _ = &cam.feature;
        Ok((k, pose))
    }
}
