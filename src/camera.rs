//! Pinhole intrinsics `K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]` with pixel centres at integer
//! coordinates: `u = (fx·x + s·y)/z + cx`, `v = fy·y/z + cy`; the image spans
//! `[-0.5, W-0.5] × [-0.5, H-0.5]`.

use nalgebra::Matrix3;

/// Calibrated pinhole intrinsics (pixels).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intrinsics {
    /// Focal length along x (K[0][0]), pixels.
    pub fx: f64,
    /// Focal length along y (K[1][1]), pixels.
    pub fy: f64,
    /// Principal point column (K[0][2]), pixels.
    pub cx: f64,
    /// Principal point row (K[1][2]), pixels.
    pub cy: f64,
    /// Skew `s` (K[0][1]).
    pub skew: f64,
}

/// Focal lengths at or beyond this many pixels are refused (no real camera; it would make
/// projections overflow).
pub const MAX_FOCAL_PX: f64 = 1e7;

impl Intrinsics {
    /// Parses and validates a 3×3 row-major K: finite, `K[1][0] = K[2][0] = K[2][1] = 0`,
    /// `K[2][2] = 1`, `fx > 0`, `fy > 0`.
    pub fn from_json(value: &serde_json::Value) -> Result<Self, String> {
        let rows = crate::transform::parse_matrix(value, 3, 3).map_err(|e| format!("K: {e}"))?;
        let k = Intrinsics {
            fx: rows[0][0],
            fy: rows[1][1],
            cx: rows[0][2],
            cy: rows[1][2],
            skew: rows[0][1],
        };
        if rows[1][0] != 0.0 || rows[2][0] != 0.0 || rows[2][1] != 0.0 || rows[2][2] != 1.0 {
            return Err(format!(
                "K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]], found rows {:?}, {:?}",
                rows[1], rows[2]
            ));
        }
        if k.fx <= 0.0 || k.fy <= 0.0 {
            return Err(format!(
                "K focal lengths must be positive, found fx = {}, fy = {}",
                k.fx, k.fy
            ));
        }
        if k.fx >= MAX_FOCAL_PX || k.fy >= MAX_FOCAL_PX {
            return Err(format!(
                "K focal lengths must be below {MAX_FOCAL_PX:e} pixels, found fx = {}, fy = {}",
                k.fx, k.fy
            ));
        }
        Ok(k)
    }

    /// The 3×3 matrix.
    pub fn matrix(&self) -> Matrix3<f64> {
        Matrix3::new(
            self.fx, self.skew, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0,
        )
    }

    /// K for rendering a `width×height` image at `new_width×new_height`:
    /// `sx = W'/W`, `fx' = fx·sx`, `s' = s·sx`, `cx' = (cx + 0.5)·sx − 0.5`; likewise for y.
    pub fn scaled(&self, width: u32, height: u32, new_width: u32, new_height: u32) -> Self {
        let sx = f64::from(new_width) / f64::from(width);
        let sy = f64::from(new_height) / f64::from(height);
        Intrinsics {
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: (self.cx + 0.5) * sx - 0.5,
            cy: (self.cy + 0.5) * sy - 0.5,
            skew: self.skew * sx,
        }
    }

    /// Unprojects pixel (col, row) at depth `depth_m` (z): `p = d · K⁻¹ · [col, row, 1]ᵀ`.
    #[inline]
    pub fn unproject(&self, col: f64, row: f64, depth_m: f64) -> [f64; 3] {
        let y = (row - self.cy) / self.fy;
        let x = (col - self.cx - self.skew * y) / self.fx;
        [x * depth_m, y * depth_m, depth_m]
    }

    /// Projects a camera-frame point to continuous pixel coordinates (u, v); z must be > 0.
    #[inline]
    pub fn project(&self, p: [f64; 3]) -> (f64, f64) {
        (
            (self.fx * p[0] + self.skew * p[1]) / p[2] + self.cx,
            self.fy * p[1] / p[2] + self.cy,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use serde_json::json;

    proptest! {
        #[test]
        fn unproject_then_project_is_identity(col in -0.5f64..640.0, row in -0.5f64..480.0, d in 0.05f64..10.0, s in -2.0f64..2.0) {
            let k = Intrinsics { fx: 600.0, fy: 590.0, cx: 320.5, cy: 239.0, skew: s };
            let (u, v) = k.project(k.unproject(col, row, d));
            prop_assert!((u - col).abs() < 1e-9 && (v - row).abs() < 1e-9);
        }
    }

    #[test]
    fn scaling_keeps_the_image_extent() {
        // The image border -0.5 maps to -0.5 and W-0.5 maps to W'-0.5.
        let k = Intrinsics {
            fx: 100.0,
            fy: 100.0,
            cx: 49.5,
            cy: 29.5,
            skew: 0.0,
        };
        let k2 = k.scaled(100, 60, 50, 30);
        assert_eq!((k2.fx, k2.cx, k2.cy), (50.0, 24.5, 14.5));
        let p = k.unproject(99.5, 59.5, 2.0);
        let (u, v) = k2.project(p);
        assert!((u - 49.5).abs() < 1e-12 && (v - 29.5).abs() < 1e-12);
    }

    #[test]
    fn rejects_malformed_k() {
        assert!(Intrinsics::from_json(&json!([[1, 0, 0], [0, 1, 0], [0, 0, 1]])).is_ok());
        assert!(
            Intrinsics::from_json(&json!([[0, 0, 0], [0, 1, 0], [0, 0, 1]]))
                .unwrap_err()
                .contains("positive")
        );
        assert!(Intrinsics::from_json(&json!([[1, 0, 0], [0, 1, 0], [0, 0, 2]])).is_err());
        assert!(Intrinsics::from_json(&json!([[1, 0], [0, 1]])).is_err());
    }
}
