//! Independent math for checking banks: quaternion → matrix by the textbook formula,
//! 4×4 products, JSON number lists.

use serde_json::Value;

/// Row-major 4×4 `cam_from_robot` from `robot_from_cam` = translation + xyzw quaternion
/// (normalised), by the textbook quaternion-to-matrix formula.
pub fn cam_from_robot_of_quaternion(t: [f64; 3], q: [f64; 4]) -> [[f64; 4]; 4] {
    let n = q.iter().map(|x| x * x).sum::<f64>().sqrt();
    let [x, y, z, w] = q.map(|v| v / n);
    let r = [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - z * w),
            2.0 * (x * z + y * w),
        ],
        [
            2.0 * (x * y + z * w),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - x * w),
        ],
        [
            2.0 * (x * z - y * w),
            2.0 * (y * z + x * w),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ];
    // Inverse of [R | t] is [Rᵀ | −Rᵀ t].
    let mut m = [[0.0; 4]; 4];
    for i in 0..3 {
        for j in 0..3 {
            m[i][j] = r[j][i];
        }
        m[i][3] = -(0..3).map(|k| r[k][i] * t[k]).sum::<f64>();
    }
    m[3][3] = 1.0;
    m
}

pub fn as_f64s(v: &Value) -> Vec<f64> {
    match v {
        Value::Array(a) => a.iter().flat_map(as_f64s).collect(),
        other => vec![other.as_f64().unwrap()],
    }
}

pub fn mat4_mul(a: &[f64], b: &[f64]) -> Vec<f64> {
    let mut out = vec![0.0; 16];
    for i in 0..4 {
        for j in 0..4 {
            out[4 * i + j] = (0..4).map(|k| a[4 * i + k] * b[4 * k + j]).sum();
        }
    }
    out
}

/// PSNR in dB of two RGB8 buffers of the same size (infinite when equal).
pub fn psnr(a: &[u8], b: &[u8]) -> f64 {
    assert_eq!(a.len(), b.len(), "images of different sizes");
    let mse = a
        .iter()
        .zip(b)
        .map(|(&x, &y)| (x as f64 - y as f64).powi(2))
        .sum::<f64>()
        / a.len() as f64;
    if mse == 0.0 {
        f64::INFINITY
    } else {
        10.0 * (255.0f64 * 255.0 / mse).log10()
    }
}
