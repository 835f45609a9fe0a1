//! Calibration from per-frame columns, shared by every input format that has them (LeRobot
//! and RLDS): which convention a pose column follows ([`PoseConvention`]), which camera a column
//! belongs to ([`CameraColumn`]), and the `cam_from_robot` a column's values give.

use crate::transform::{parse_pose, rigid, rigid_inverse};
use nalgebra::{Matrix3, Matrix4, Rotation3, Vector3};
use std::str::FromStr;

/// How a per-frame pose column maps points.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PoseConvention {
    /// A 4×4 camera pose: maps camera-frame points into the robot frame.
    RobotFromCam,
    /// A 4×4 extrinsic matrix: maps robot-frame points into the camera frame.
    CamFromRobot,
    /// DROID's 6-vector `[x, y, z, rx, ry, rz]`: the camera pose (camera → robot base), with
    /// scipy's *extrinsic* `"xyz"` Euler angles in radians: `R = Rz(rz)·Ry(ry)·Rx(rx)`.
    DroidXyzEuler,
}

impl PoseConvention {
    /// The flag value.
    pub fn name(self) -> &'static str {
        match self {
            PoseConvention::RobotFromCam => "robot_from_cam",
            PoseConvention::CamFromRobot => "cam_from_robot",
            PoseConvention::DroidXyzEuler => "droid-xyz-euler",
        }
    }

    /// Numbers per row the column must hold.
    pub fn values(self) -> usize {
        match self {
            PoseConvention::DroidXyzEuler => 6,
            _ => 16,
        }
    }
}

impl FromStr for PoseConvention {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        Ok(match s {
            "robot_from_cam" => PoseConvention::RobotFromCam,
            "cam_from_robot" => PoseConvention::CamFromRobot,
            "droid-xyz-euler" => PoseConvention::DroidXyzEuler,
            _ => {
                return Err(format!(
                    "`{s}` is not one of robot_from_cam, cam_from_robot, droid-xyz-euler"
                ));
            }
        })
    }
}

/// `[CAMERA=]COLUMN`: a per-frame column, for one camera or (bare) for the only camera.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct CameraColumn {
    /// The camera key, when given.
    pub camera: Option<String>,
    /// The column (feature) name.
    pub column: String,
}

impl FromStr for CameraColumn {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let (camera, column) = match s.split_once('=') {
            Some((c, col)) => (Some(c.to_string()), col.to_string()),
            None => (None, s.to_string()),
        };
        if column.is_empty() || camera.as_deref() == Some("") {
            return Err(format!("`{s}` is not [CAMERA=]COLUMN"));
        }
        Ok(CameraColumn { camera, column })
    }
}

/// The column of `cols` (`--intrinsics-column` / `--pose-column`, named by `flag`) for the camera
/// called any of `names`: one naming it, or a bare one when the run has one camera.
pub fn pick_column(
    cols: &[CameraColumn],
    names: &[&str],
    n_cameras: usize,
    flag: &str,
) -> crate::error::Result<Option<String>> {
    let mut found = None;
    for c in cols {
        match &c.camera {
            Some(cam) if names.contains(&cam.as_str()) => found = Some(c.column.clone()),
            Some(_) => {}
            None if n_cameras == 1 => found = Some(c.column.clone()),
            None => {
                return Err(crate::error::Error::Config(format!(
                    "{flag} {}: with several cameras, name the camera: {flag} CAMERA=COLUMN",
                    c.column
                )));
            }
        }
    }
    Ok(found)
}

/// The `cam_from_robot` a pose column's values give under `convention`.
pub fn pose_from_column(
    v: &[f64],
    convention: PoseConvention,
) -> std::result::Result<Matrix4<f64>, String> {
    let robot_from_cam = |m: Matrix4<f64>| rigid_inverse(&m);
    match convention {
        PoseConvention::DroidXyzEuler => {
            if v.len() != 6 || v.iter().any(|x| !x.is_finite()) {
                return Err(format!("expected 6 finite numbers, found {v:?}"));
            }
            let r = droid_rotation(v[3], v[4], v[5]);
            let m = rigid(&r, &Vector3::new(v[0], v[1], v[2]));
            // Through the same checks as a table pose (bounds, rigidity).
            let rows: Vec<Vec<f64>> = (0..4)
                .map(|i| (0..4).map(|j| m[(i, j)]).collect())
                .collect();
            Ok(robot_from_cam(parse_pose(&serde_json::json!(rows))?))
        }
        _ => {
            let rows: Vec<Vec<f64>> = v.chunks(4).map(<[f64]>::to_vec).collect();
            let m = parse_pose(&serde_json::json!(rows))?;
            Ok(if convention == PoseConvention::RobotFromCam {
                robot_from_cam(m)
            } else {
                m
            })
        }
    }
}

/// scipy's `Rotation.from_euler("xyz", [rx, ry, rz])` (lowercase = extrinsic axes):
/// `R = Rz(rz) · Ry(ry) · Rx(rx)`.
pub fn droid_rotation(rx: f64, ry: f64, rz: f64) -> Matrix3<f64> {
    let x = Rotation3::from_axis_angle(&Vector3::x_axis(), rx);
    let y = Rotation3::from_axis_angle(&Vector3::y_axis(), ry);
    let z = Rotation3::from_axis_angle(&Vector3::z_axis(), rz);
    *(z * y * x).matrix()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn camera_columns_parse() {
        assert_eq!(
            "observation.images.front=observation.front.k".parse(),
            Ok(CameraColumn {
                camera: Some("observation.images.front".into()),
                column: "observation.front.k".into()
            })
        );
        assert_eq!(
            "k".parse(),
            Ok(CameraColumn {
                camera: None,
                column: "k".into()
            })
        );
        assert!("=k".parse::<CameraColumn>().is_err());
    }

    #[test]
    fn droid_euler_is_extrinsic_xyz() {
        // Extrinsic x then z by 90°: x → x → y; y → z → z... check on basis vectors.
        let r = droid_rotation(
            std::f64::consts::FRAC_PI_2,
            0.0,
            std::f64::consts::FRAC_PI_2,
        );
        // Rx(90°) maps y → z, then Rz(90°) keeps z: so R·y = z.
        let ry = r * Vector3::y();
        assert!((ry - Vector3::z()).norm() < 1e-12, "{ry}");
        // Rx keeps x, Rz(90°) maps x → y: R·x = y.
        let rx = r * Vector3::x();
        assert!((rx - Vector3::y()).norm() < 1e-12, "{rx}");
    }

    #[test]
    fn pose_conventions_agree() {
        let r = droid_rotation(0.3, -0.2, 1.1);
        let t = Vector3::new(0.5, -0.1, 0.8);
        let robot_from_cam = rigid(&r, &t);
        let flat: Vec<f64> = (0..4)
            .flat_map(|i| (0..4).map(move |j| robot_from_cam[(i, j)]))
            .collect();
        let a = pose_from_column(&flat, PoseConvention::RobotFromCam).unwrap();
        let b = pose_from_column(
            &[0.5, -0.1, 0.8, 0.3, -0.2, 1.1],
            PoseConvention::DroidXyzEuler,
        )
        .unwrap();
        let inv = rigid_inverse(&robot_from_cam);
        let flat_inv: Vec<f64> = (0..4)
            .flat_map(|i| (0..4).map(move |j| inv[(i, j)]))
            .collect();
        let c = pose_from_column(&flat_inv, PoseConvention::CamFromRobot).unwrap();
        assert!((a - inv).norm() < 1e-12 && (b - inv).norm() < 1e-12 && (c - inv).norm() < 1e-12);
        assert!(pose_from_column(&[0.0; 6][..5], PoseConvention::DroidXyzEuler).is_err());
    }
}
