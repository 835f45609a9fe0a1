//! Host-side (f64) rigid-transform and quaternion helpers. Quaternions are `xyzw` (scalar
//! last); transforms are named `a_from_b` (`p_a = a_from_b · p_b`), as everywhere in viewbank.

/// A 3×3 matrix, row-major.
pub type Mat3 = [[f64; 3]; 3];
/// A quaternion `[x, y, z, w]`.
pub type Quat = [f64; 4];

/// Hamilton product `a ⊗ b` (rotation b first, then a).
pub fn quat_mul(a: &Quat, b: &Quat) -> Quat {
    let [ax, ay, az, aw] = *a;
    let [bx, by, bz, bw] = *b;
    [
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ]
}

/// The conjugate (the inverse of a unit quaternion).
pub fn quat_conj(q: &Quat) -> Quat {
    [-q[0], -q[1], -q[2], q[3]]
}

/// `q / ‖q‖` (returned unchanged when ‖q‖ is 0).
pub fn quat_normalize(q: &Quat) -> Quat {
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    if n > 0.0 { q.map(|v| v / n) } else { *q }
}

/// Sign canonicalization: `q` or `−q`, whichever has `w ≥ 0`.
pub fn quat_canonical(q: &Quat) -> Quat {
    if q[3] < 0.0 { q.map(|v| -v) } else { *q }
}

/// Rotation matrix of a unit quaternion.
pub fn rot_from_quat(q: &Quat) -> Mat3 {
    let [x, y, z, w] = *q;
    [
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
    ]
}

/// Unit quaternion of a rotation matrix (Shepperd's method), canonicalized to `w ≥ 0`.
pub fn quat_from_rot(m: &Mat3) -> Quat {
    let tr = m[0][0] + m[1][1] + m[2][2];
    let q = if tr > 0.0 {
        let s = (tr + 1.0).sqrt() * 2.0;
        [
            (m[2][1] - m[1][2]) / s,
            (m[0][2] - m[2][0]) / s,
            (m[1][0] - m[0][1]) / s,
            0.25 * s,
        ]
    } else if m[0][0] > m[1][1] && m[0][0] > m[2][2] {
        let s = (1.0 + m[0][0] - m[1][1] - m[2][2]).sqrt() * 2.0;
        [
            0.25 * s,
            (m[0][1] + m[1][0]) / s,
            (m[0][2] + m[2][0]) / s,
            (m[2][1] - m[1][2]) / s,
        ]
    } else if m[1][1] > m[2][2] {
        let s = (1.0 + m[1][1] - m[0][0] - m[2][2]).sqrt() * 2.0;
        [
            (m[0][1] + m[1][0]) / s,
            0.25 * s,
            (m[1][2] + m[2][1]) / s,
            (m[0][2] - m[2][0]) / s,
        ]
    } else {
        let s = (1.0 + m[2][2] - m[0][0] - m[1][1]).sqrt() * 2.0;
        [
            (m[0][2] + m[2][0]) / s,
            (m[1][2] + m[2][1]) / s,
            0.25 * s,
            (m[1][0] - m[0][1]) / s,
        ]
    };
    quat_canonical(&quat_normalize(&q))
}

/// `m · v`.
pub fn mat_vec(m: &Mat3, v: &[f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|i| m[i][0] * v[0] + m[i][1] * v[1] + m[i][2] * v[2])
}

/// `mᵀ`.
pub fn transpose(m: &Mat3) -> Mat3 {
    [0, 1, 2].map(|i| [m[0][i], m[1][i], m[2][i]])
}

/// The 4×4 matrix `L(a)` with `L(a) · b = a ⊗ b` (columns are `a ⊗ e_j`).
pub fn quat_left_matrix(a: &Quat) -> [[f64; 4]; 4] {
    columns(|e| quat_mul(a, e))
}

/// The 4×4 matrix `S(a)` with `S(a) · b = a ⊗ b ⊗ a*` (conjugation by a).
pub fn quat_conjugation_matrix(a: &Quat) -> [[f64; 4]; 4] {
    let ac = quat_conj(a);
    columns(|e| quat_mul(&quat_mul(a, e), &ac))
}

fn columns(f: impl Fn(&Quat) -> Quat) -> [[f64; 4]; 4] {
    let mut m = [[0.0; 4]; 4];
    for j in 0..4 {
        let mut e = [0.0; 4];
        e[j] = 1.0;
        let c = f(&e);
        for i in 0..4 {
            m[i][j] = c[i];
        }
    }
    m
}

/// A rigid transform `[R | t]` split out of a row-major 4×4 matrix.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rigid {
    /// Rotation R, row-major.
    pub rotation: Mat3,
    /// Translation t (metres for poses).
    pub translation: [f64; 3],
}

impl Rigid {
    /// From a row-major 4×4 matrix (the bottom row is ignored).
    pub fn from_matrix(m: &[f64; 16]) -> Rigid {
        Rigid {
            rotation: [0, 1, 2].map(|i| [m[4 * i], m[4 * i + 1], m[4 * i + 2]]),
            translation: [m[3], m[7], m[11]],
        }
    }

    /// The inverse `[Rᵀ | −Rᵀ t]`.
    pub fn inverse(&self) -> Rigid {
        let rt = transpose(&self.rotation);
        let translation = mat_vec(&rt, &self.translation).map(|v| -v);
        Rigid {
            rotation: rt,
            translation,
        }
    }

    /// `R p + t`.
    pub fn apply(&self, p: &[f64; 3]) -> [f64; 3] {
        let rp = mat_vec(&self.rotation, p);
        [0, 1, 2].map(|i| rp[i] + self.translation[i])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quat_matrix_round_trip_and_product() {
        // 90° about z: R = [[0,-1,0],[1,0,0],[0,0,1]], q = (0, 0, sin 45°, cos 45°).
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let qz = [0.0, 0.0, h, h];
        let rz = rot_from_quat(&qz);
        let want = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]];
        for i in 0..3 {
            for j in 0..3 {
                assert!((rz[i][j] - want[i][j]).abs() < 1e-15);
            }
        }
        let back = quat_from_rot(&rz);
        for i in 0..4 {
            assert!((back[i] - qz[i]).abs() < 1e-15);
        }
        // 180° about x (w = 0) takes the first branch-free path.
        let qx = quat_from_rot(&[[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]);
        assert_eq!(qx, [1.0, 0.0, 0.0, 0.0]);
        // Two 90° turns about z are a 180° turn: (0,0,1,0).
        let q2 = quat_mul(&qz, &qz);
        assert!((q2[2] - 1.0).abs() < 1e-15 && q2[3].abs() < 1e-15);
        // L(a) b = a ⊗ b.
        let a = quat_normalize(&[0.1, -0.3, 0.2, 0.9]);
        let b = quat_normalize(&[-0.5, 0.4, 0.1, 0.7]);
        let l = quat_left_matrix(&a);
        let ab = quat_mul(&a, &b);
        for i in 0..4 {
            let v: f64 = (0..4).map(|j| l[i][j] * b[j]).sum();
            assert!((v - ab[i]).abs() < 1e-15);
        }
    }
}
