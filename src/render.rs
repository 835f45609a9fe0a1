//! Which renderer draws a bank's views, and drawing one view with it: the point splat
//! ([`crate::splat`], one point per source pixel) or the crack-free mesh ([`crate::mesh`],
//! the default for new banks). The choice and its parameters are part of the bank config
//! (`render`; absent for points banks, which keeps their bytes as before the mesh existed).

use crate::camera::Intrinsics;
use crate::mesh::{MeshParams, MeshScratch, MeshSurface, render_mesh_view};
use crate::splat::{PointCloud, SplatScratch, splat_view};
use nalgebra::Matrix4;
use serde::{Deserialize, Serialize};

/// The renderer of a bank's views (`--render`). In the config its parameters are written as
/// the shortest decimals that round-trip their f32 values (`0.04`, not `0.03999999910593033`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(into = "RendererRecord", from = "RendererRecord")]
pub enum Renderer {
    /// z-buffered point splat: a point per valid source pixel, nearest wins.
    Points,
    /// A triangle mesh over the source pixels, cut at depth discontinuities, rasterized with
    /// area-averaged colour when the output is smaller than the source.
    Mesh(MeshParams),
}

/// [`Renderer`] as the config records it.
#[derive(Clone, Copy, Debug, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
enum RendererRecord {
    Points,
    Mesh { depth_rtol: f64, footprint_k: f64 },
}

/// The f64 whose shortest decimal is the f32's.
fn short(x: f32) -> f64 {
    x.to_string().parse().unwrap_or(f64::from(x))
}

impl From<Renderer> for RendererRecord {
    fn from(r: Renderer) -> Self {
        match r {
            Renderer::Points => RendererRecord::Points,
            Renderer::Mesh(p) => RendererRecord::Mesh {
                depth_rtol: short(p.depth_rtol),
                footprint_k: short(p.footprint_k),
            },
        }
    }
}

impl From<RendererRecord> for Renderer {
    fn from(r: RendererRecord) -> Self {
        match r {
            RendererRecord::Points => Renderer::Points,
            RendererRecord::Mesh {
                depth_rtol,
                footprint_k,
            } => Renderer::Mesh(MeshParams {
                depth_rtol: depth_rtol as f32,
                footprint_k: footprint_k as f32,
            }),
        }
    }
}

impl Default for Renderer {
    fn default() -> Self {
        Renderer::Mesh(MeshParams::default())
    }
}

impl Renderer {
    /// The flag value (`points` or `mesh`).
    pub fn name(&self) -> &'static str {
        match self {
            Renderer::Points => "points",
            Renderer::Mesh(_) => "mesh",
        }
    }

    /// What the bank config records: nothing for points (older banks read as points).
    pub fn for_config(&self) -> Option<Renderer> {
        match self {
            Renderer::Points => None,
            r => Some(*r),
        }
    }

    /// The renderer a bank config records (`None`: points).
    pub fn from_config(recorded: Option<&Renderer>) -> Renderer {
        recorded.copied().unwrap_or(Renderer::Points)
    }

    /// One line for `inspect`: `mesh (depth rtol 0.04, footprint k 5)` or `points`.
    pub fn describe(&self) -> String {
        match self {
            Renderer::Points => "points (z-buffered splat)".into(),
            Renderer::Mesh(p) => format!(
                "mesh (depth rtol {}, footprint k {})",
                p.depth_rtol, p.footprint_k
            ),
        }
    }

    /// Checks the parameters.
    pub fn validate(&self) -> Result<(), String> {
        match self {
            Renderer::Points => Ok(()),
            Renderer::Mesh(p) => p.validate(),
        }
    }
}

/// A frame's geometry prepared for its renderer.
pub enum Surface {
    /// Points for the splat.
    Points(PointCloud),
    /// A mesh surface.
    Mesh(MeshSurface, MeshParams),
}

impl Surface {
    /// An empty surface for `renderer`.
    pub fn new(renderer: &Renderer) -> Surface {
        match renderer {
            Renderer::Points => Surface::Points(PointCloud::default()),
            Renderer::Mesh(p) => Surface::Mesh(MeshSurface::default(), *p),
        }
    }

    /// Fills the surface from a metric depth map (`0`, negative or non-finite = missing) and
    /// its colours, at `width×height` with intrinsics `k`.
    pub fn fill_from_depth(
        &mut self,
        depth_m: &[f32],
        rgb: &[u8],
        width: u32,
        height: u32,
        k: &Intrinsics,
    ) {
        match self {
            Surface::Points(c) => c.fill_from_depth(depth_m, rgb, width, height, k),
            Surface::Mesh(m, _) => m.fill_from_depth(depth_m, rgb, width, height, k),
        }
    }

    /// Whether it has no valid geometry at all.
    pub fn is_empty(&self) -> bool {
        match self {
            Surface::Points(c) => c.is_empty(),
            Surface::Mesh(m, _) => m.valid_vertices() == 0,
        }
    }

    /// Renders the view `cam_k_from_cam` with output intrinsics `k` at `width×height` into
    /// `rgb_out` / `mask_out`; returns the valid pixels. Uses this thread's scratch buffers.
    pub fn render(
        &self,
        cam_k_from_cam: &Matrix4<f64>,
        k: &Intrinsics,
        (width, height): (u32, u32),
        rgb_out: &mut [u8],
        mask_out: &mut [u8],
    ) -> u64 {
        match self {
            Surface::Points(cloud) => SPLAT.with_borrow_mut(|scratch| {
                splat_view(
                    cloud,
                    cam_k_from_cam,
                    k,
                    width,
                    height,
                    scratch,
                    rgb_out,
                    mask_out,
                )
            }),
            Surface::Mesh(surface, params) => MESH.with_borrow_mut(|scratch| {
                render_mesh_view(
                    surface,
                    cam_k_from_cam,
                    k,
                    width,
                    height,
                    params,
                    scratch,
                    rgb_out,
                    mask_out,
                )
            }),
        }
    }
}

thread_local! {
    /// Each render thread's z-buffers, kept across views and frames.
    static SPLAT: std::cell::RefCell<SplatScratch> = std::cell::RefCell::new(SplatScratch::default());
    static MESH: std::cell::RefCell<MeshScratch> = std::cell::RefCell::new(MeshScratch::default());
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn points_banks_record_nothing_and_mesh_banks_their_parameters() {
        assert_eq!(Renderer::Points.for_config(), None);
        let mesh = Renderer::default();
        let json = serde_json::to_string(&mesh.for_config()).unwrap();
        assert_eq!(
            json,
            r#"{"kind":"mesh","depth_rtol":0.04,"footprint_k":5.0}"#
        );
        let back: Option<Renderer> = serde_json::from_str(&json).unwrap();
        assert_eq!(Renderer::from_config(back.as_ref()), mesh);
        assert_eq!(Renderer::from_config(None), Renderer::Points);
    }
}
