//! Rigid transforms named by what they map (`a_from_b`: `p_a = a_from_b · p_b`), stored as 4×4
//! homogeneous `f64` matrices, plus parsing and validation of the two pose forms the dataset
//! format accepts (a 4×4 row-major matrix, or translation + `xyzw` quaternion).

use nalgebra::{Matrix3, Matrix4, Quaternion, UnitQuaternion, Vector3};

/// Orthonormality tolerance on `RᵀR − I` (max abs entry) and on the bottom row.
pub const ROTATION_TOL: f64 = 1e-6;
/// Tolerance on a quaternion's norm before it is normalized.
pub const QUATERNION_NORM_TOL: f64 = 1e-3;

/// Builds a 4×4 rigid transform from a rotation matrix and a translation.
pub fn rigid(rotation: &Matrix3<f64>, translation: &Vector3<f64>) -> Matrix4<f64> {
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(rotation);
    m.fixed_view_mut::<3, 1>(0, 3).copy_from(translation);
    m
}

/// The rotation block of a rigid transform.
pub fn rotation_of(m: &Matrix4<f64>) -> Matrix3<f64> {
    m.fixed_view::<3, 3>(0, 0).into_owned()
}

/// The translation column of a rigid transform.
pub fn translation_of(m: &Matrix4<f64>) -> Vector3<f64> {
    m.fixed_view::<3, 1>(0, 3).into_owned()
}

/// Inverse of a rigid transform: `b_from_a = [Rᵀ | −Rᵀ t]` for `a_from_b = [R | t]`.
pub fn rigid_inverse(a_from_b: &Matrix4<f64>) -> Matrix4<f64> {
    let r_t = rotation_of(a_from_b).transpose();
    rigid(&r_t, &(-(r_t * translation_of(a_from_b))))
}

/// Rotation angle of a rotation matrix in degrees, robust near 0 and 180.
pub fn rotation_angle_deg(r: &Matrix3<f64>) -> f64 {
    let cos = ((r.trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
    let skew = Vector3::new(
        r[(2, 1)] - r[(1, 2)],
        r[(0, 2)] - r[(2, 0)],
        r[(1, 0)] - r[(0, 1)],
    );
    let sin = skew.norm() / 2.0;
    sin.atan2(cos).to_degrees()
}

/// Max abs entry of `RᵀR − I`, and the determinant.
pub fn orthonormality_error(r: &Matrix3<f64>) -> (f64, f64) {
    let e = (r.transpose() * r - Matrix3::identity()).abs().max();
    (e, r.determinant())
}

/// Parses a pose given as JSON: a 4×4 row-major nested array, or
/// `{"translation": [x, y, z], "quaternion_xyzw": [x, y, z, w]}` (metres, unit quaternion).
/// Errors are short messages; the caller adds file, line and key.
pub fn parse_pose(value: &serde_json::Value) -> Result<Matrix4<f64>, String> {
    let m = parse_pose_unbounded(value)?;
    let t = translation_of(&m).norm();
    if t > MAX_CALIBRATION_TRANSLATION_M {
        return Err(format!(
            "translation |t| = {t:e} m is beyond {MAX_CALIBRATION_TRANSLATION_M:e} m (not a camera calibration)"
        ));
    }
    Ok(m)
}

/// Largest camera translation accepted in a calibration, metres (a bound far beyond any real
/// rig that keeps every composed transform finite).
pub const MAX_CALIBRATION_TRANSLATION_M: f64 = 1e4;

fn parse_pose_unbounded(value: &serde_json::Value) -> Result<Matrix4<f64>, String> {
    match value {
        serde_json::Value::Array(_) => {
            let rows = parse_matrix(value, 4, 4)?;
            let mut m = Matrix4::zeros();
            for (i, row) in rows.iter().enumerate() {
                for (j, x) in row.iter().enumerate() {
                    m[(i, j)] = *x;
                }
            }
            let bottom = [m[(3, 0)], m[(3, 1)], m[(3, 2)], m[(3, 3)] - 1.0];
            if bottom.iter().any(|x| x.abs() > ROTATION_TOL) {
                return Err(format!(
                    "bottom row must be [0, 0, 0, 1], found [{}, {}, {}, {}]",
                    m[(3, 0)],
                    m[(3, 1)],
                    m[(3, 2)],
                    m[(3, 3)]
                ));
            }
            let (err, det) = orthonormality_error(&rotation_of(&m));
            if err > ROTATION_TOL || det <= 0.0 {
                return Err(format!(
                    "rotation is not orthonormal within {ROTATION_TOL:e} (max |RᵀR−I| = {err:.3e}, det = {det:.6})"
                ));
            }
            Ok(rigid(&rotation_of(&m), &translation_of(&m)))
        }
        serde_json::Value::Object(map) => {
            for key in map.keys() {
                if key != "translation" && key != "quaternion_xyzw" {
                    return Err(format!(
                        "unexpected key `{key}` (expected `translation` and `quaternion_xyzw`)"
                    ));
                }
            }
            let t = parse_vector(map.get("translation"), 3, "translation")?;
            let q = parse_vector(map.get("quaternion_xyzw"), 4, "quaternion_xyzw")?;
            let quat = Quaternion::new(q[3], q[0], q[1], q[2]);
            let norm = quat.norm();
            if (norm - 1.0).abs() > QUATERNION_NORM_TOL {
                return Err(format!(
                    "quaternion norm is {norm:.6}, expected 1 within {QUATERNION_NORM_TOL:e}"
                ));
            }
            let r = UnitQuaternion::from_quaternion(quat).to_rotation_matrix();
            Ok(rigid(r.matrix(), &Vector3::new(t[0], t[1], t[2])))
        }
        _ => Err("expected a 4x4 matrix or {translation, quaternion_xyzw}".into()),
    }
}

/// Parses a `rows × cols` nested JSON array of finite numbers.
pub fn parse_matrix(
    value: &serde_json::Value,
    rows: usize,
    cols: usize,
) -> Result<Vec<Vec<f64>>, String> {
    let shape_err = || format!("expected a {rows}x{cols} nested array of numbers");
    let arr = value.as_array().ok_or_else(shape_err)?;
    if arr.len() != rows {
        return Err(format!("{} (found {} rows)", shape_err(), arr.len()));
    }
    arr.iter()
        .map(|row| {
            let row = row.as_array().ok_or_else(shape_err)?;
            if row.len() != cols {
                return Err(format!("{} (found a row of {})", shape_err(), row.len()));
            }
            row.iter().map(finite_number).collect()
        })
        .collect()
}

fn parse_vector(
    value: Option<&serde_json::Value>,
    n: usize,
    key: &str,
) -> Result<Vec<f64>, String> {
    let value = value.ok_or_else(|| format!("missing `{key}`"))?;
    let arr = value
        .as_array()
        .filter(|a| a.len() == n)
        .ok_or_else(|| format!("`{key}` must be an array of {n} numbers"))?;
    arr.iter().map(finite_number).collect()
}

/// A JSON number that is finite.
pub fn finite_number(v: &serde_json::Value) -> Result<f64, String> {
    match v.as_f64() {
        Some(x) if x.is_finite() => Ok(x),
        Some(x) => Err(format!("non-finite number {x}")),
        None => Err(format!("expected a number, found {v}")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use serde_json::json;

    fn rotation_strategy() -> impl Strategy<Value = Matrix3<f64>> {
        (-1.0f64..1.0, -1.0f64..1.0, -1.0f64..1.0, 0.0f64..3.1).prop_map(|(x, y, z, angle)| {
            let axis = Vector3::new(x, y, z + 1e-3);
            *nalgebra::Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(axis), angle)
                .matrix()
        })
    }

    proptest! {
        #[test]
        fn compose_with_inverse_is_identity(r in rotation_strategy(), t in prop::array::uniform3(-2.0f64..2.0)) {
            let a_from_b = rigid(&r, &Vector3::from(t));
            let b_from_a = rigid_inverse(&a_from_b);
            prop_assert!(((a_from_b * b_from_a) - Matrix4::identity()).abs().max() < 1e-12);
            prop_assert!(((b_from_a * a_from_b) - Matrix4::identity()).abs().max() < 1e-12);
        }

        #[test]
        fn angle_matches_construction(r in rotation_strategy()) {
            let q = UnitQuaternion::from_matrix(&r);
            prop_assert!((rotation_angle_deg(&r) - q.angle().to_degrees()).abs() < 1e-6);
        }
    }

    #[test]
    fn parses_both_forms_to_the_same_matrix() {
        let q = UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1);
        let t = [0.1, -0.2, 0.9];
        let m = rigid(q.to_rotation_matrix().matrix(), &Vector3::from(t));
        let rows: Vec<Vec<f64>> = (0..4)
            .map(|i| (0..4).map(|j| m[(i, j)]).collect())
            .collect();
        let from_matrix = parse_pose(&json!(rows)).unwrap();
        let from_quat =
            parse_pose(&json!({"translation": t, "quaternion_xyzw": [q.i, q.j, q.k, q.w]}))
                .unwrap();
        assert!((from_matrix - from_quat).abs().max() < 1e-12);
    }

    #[test]
    fn rejects_bad_rotations_and_quaternions() {
        let skewed = json!([[1.0, 1e-5, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]);
        assert!(parse_pose(&skewed).unwrap_err().contains("orthonormal"));
        let mirror = json!([[-1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]);
        assert!(parse_pose(&mirror).is_err());
        let long_q = json!({"translation": [0, 0, 0], "quaternion_xyzw": [0, 0, 0, 1.002]});
        assert!(parse_pose(&long_q).unwrap_err().contains("norm"));
        // Within tolerance: normalized.
        let ok_q = json!({"translation": [0, 0, 0], "quaternion_xyzw": [0, 0, 0, 1.0005]});
        let m = parse_pose(&ok_q).unwrap();
        assert!((m - Matrix4::identity()).abs().max() < 1e-12);
    }
}
