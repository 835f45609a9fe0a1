//! Per-frame work, pure apart from the recycled buffers: from a decoded frame and its metric
//! depth to the frame's kept views ([`render_frame`]). No threads or channels here; the
//! stages (`stages.rs`) call it on the worker pool.
//!
//! Determinism: the perturbations are drawn from [`frame_rng`]`(seed, frame id)` in batches of
//! "views still missing"; candidates are rendered in parallel but judged in draw order, and
//! the first `views` whose coverage reaches the minimum are kept.

use super::plan::Plan;
use super::pool::{PooledCloud, ViewBuffers};
use crate::bank::FailedFrame;
use crate::camera::Intrinsics;
use crate::error::{Error, Result};
use crate::imageio::{DepthMap, Rgb8, resize_rgb};
use crate::input::Frame;
use crate::perturb::frame_rng;
use crate::render::Surface;
use crate::schema::FrameRecord;
use crate::splat::coverage;
use nalgebra::Matrix4;
use rayon::prelude::*;

/// Reason recorded for a frame that never reached enough covered views.
pub const REASON_COVERAGE: &str = "coverage";
/// Reason recorded for a frame without any valid geometry.
pub const REASON_NO_GEOMETRY: &str = "no geometry";
/// Reason recorded for a frame whose metadata (id, episode, instruction) would not fit its
/// share of the shard header ([`crate::bank::shard::MAX_HEADER_BYTES`] / frames per shard).
pub const REASON_METADATA_TOO_LARGE: &str = "metadata too large";

/// Why a frame was recorded as failed and skipped (not an error: the run goes on).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FailReason {
    /// Fewer than `views` candidates reached the minimum coverage in `max_attempts` draws.
    Coverage,
    /// The geometry source gave no valid depth at all.
    NoGeometry,
    /// The frame's metadata would not fit its share of the shard header.
    MetadataTooLarge,
}

impl FailReason {
    /// The reason as recorded in the bank (`failed` metadata, `index.json`).
    pub fn as_str(self) -> &'static str {
        match self {
            FailReason::Coverage => REASON_COVERAGE,
            FailReason::NoGeometry => REASON_NO_GEOMETRY,
            FailReason::MetadataTooLarge => REASON_METADATA_TOO_LARGE,
        }
    }
}

/// A decoded frame with its geometry (the geometry stage's output).
pub(crate) struct Prepared {
    /// The frame's RGB image at its source size.
    pub image: Rgb8,
    /// Metric depth at the source size, the output size or the model's own size.
    pub depth: DepthMap,
}

/// What rendering a frame gave.
pub(crate) enum FrameOutcome {
    /// Enough views: the frame's data for its shard.
    Written(Box<FrameRecord>),
    /// Recorded as failed and skipped.
    Failed(FailedFrame),
}

/// One rendered candidate view.
pub(crate) struct Candidate {
    /// The sampled perturbation ΔT.
    pub cam_k_from_cam: Matrix4<f64>,
    /// Its RGB and mask.
    pub buffers: ViewBuffers,
    /// Valid pixels / all pixels.
    pub coverage: f32,
}

/// Samples perturbations and renders one frame's views from its image and metric depth.
pub(crate) fn render_frame(
    plan: &Plan<'_>,
    frame: &Frame,
    prepared: Prepared,
) -> Result<FrameOutcome> {
    let failed = |reason: FailReason| {
        Ok(FrameOutcome::Failed(FailedFrame {
            id: frame.id.clone(),
            frame_index: frame.index,
            reason: reason.as_str().to_string(),
        }))
    };
    if plan.header.oversize.contains(&frame.index) {
        return failed(FailReason::MetadataTooLarge);
    }
    let Some(FrameSurface {
        cloud,
        source_out,
        k_out,
    }) = frame_surface(plan, frame, prepared)?
    else {
        return failed(FailReason::NoGeometry);
    };
    let kept = match plan.episode_views(frame)? {
        // `--perturb-per episode`: the episode's ΔT per slot, whatever its coverage here.
        Some(slots) => {
            let deltas: Vec<Matrix4<f64>> = slots.iter().map(|v| v.cam_k_from_cam).collect();
            render_candidates(plan, &cloud, &k_out, deltas, &mut Vec::new())?
        }
        None => match select_views(plan, frame, &cloud, &k_out)? {
            Some(kept) => kept,
            None => return failed(FailReason::Coverage),
        },
    };
    drop(cloud);
    let views = kept.len();
    let mut record = FrameRecord {
        frame_index: frame.index,
        source_image: source_out.data,
        views: Vec::with_capacity(views),
        masks: Vec::with_capacity(views),
        coverage: Vec::with_capacity(views),
        cam_k_from_cam: Vec::with_capacity(views),
        cam_k_from_robot: Vec::with_capacity(views),
        cam_from_robot: frame.cam_from_robot,
        intrinsics: k_out,
        actions: frame
            .actions
            .as_ref()
            .map(|a| try_clone(&a.data, &frame.id))
            .transpose()?,
        state: frame.state.clone(),
        action_valid: frame.actions.as_ref().map(|a| {
            frame
                .action_valid
                .clone()
                .unwrap_or_else(|| vec![true; a.steps])
        }),
        lerobot: frame.lerobot,
    };
    for mut c in kept {
        match plan.opts.fill_holes {
            Some(crate::fill::FillHoles::PushPull) => crate::fill::push_pull(
                &mut c.buffers.rgb,
                &c.buffers.mask,
                plan.out_w as usize,
                plan.out_h as usize,
            ),
            None => {}
        }
        record.views.push(c.buffers.rgb);
        record.masks.push(c.buffers.mask);
        record.coverage.push(c.coverage);
        record
            .cam_k_from_robot
            .push(c.cam_k_from_cam * frame.cam_from_robot);
        record.cam_k_from_cam.push(c.cam_k_from_cam);
    }
    Ok(FrameOutcome::Written(Box::new(record)))
}

/// A frame's surface to render views from, with its stored image and K at the output size.
pub(crate) struct FrameSurface<'p> {
    /// The point cloud or mesh of the frame's depth.
    pub cloud: PooledCloud<'p>,
    /// The source image at the output size.
    pub source_out: Rgb8,
    /// K at the output size.
    pub k_out: Intrinsics,
}

/// Builds the frame's surface from its decoded image and depth (`None`: no valid depth at all).
pub(crate) fn frame_surface<'p>(
    plan: &'p Plan<'_>,
    frame: &Frame,
    prepared: Prepared,
) -> Result<Option<FrameSurface<'p>>> {
    let (ow, oh) = (plan.out_w, plan.out_h);
    let k_out = frame.k.scaled(frame.width, frame.height, ow, oh);
    let Prepared { image, depth } = prepared;
    // At the output size the source image is moved, not copied, into the record.
    let (source_full, source_out) = if (image.width, image.height) == (ow, oh) {
        (None, image)
    } else {
        let resized = resize_rgb(&image, ow, oh);
        (Some(image), resized)
    };
    let mut cloud = plan.buffers.cloud();
    let full = source_full.as_ref().unwrap_or(&source_out);
    fill_cloud(&mut cloud, frame, full, &source_out, &depth, (ow, oh))?;
    if cloud.is_empty() {
        return Ok(None);
    }
    Ok(Some(FrameSurface {
        cloud,
        source_out,
        k_out,
    }))
}

/// Renders one view per ΔT of `deltas`, in parallel, in their order (buffers from `spare`
/// first, then the pool).
pub(crate) fn render_candidates(
    plan: &Plan<'_>,
    cloud: &Surface,
    k_out: &Intrinsics,
    deltas: Vec<Matrix4<f64>>,
    spare: &mut Vec<ViewBuffers>,
) -> Result<Vec<Candidate>> {
    let (ow, oh) = (plan.out_w, plan.out_h);
    let draws: Vec<(Matrix4<f64>, ViewBuffers)> = deltas
        .into_iter()
        .map(|d| {
            let bufs = match spare.pop() {
                Some(b) => b,
                None => plan.buffers.view_buffers()?,
            };
            Ok((d, bufs))
        })
        .collect::<Result<_>>()?;
    Ok(draws
        .into_par_iter()
        .map(|(cam_k_from_cam, mut buffers)| {
            let valid = cloud.render(
                &cam_k_from_cam,
                k_out,
                (ow, oh),
                &mut buffers.rgb,
                &mut buffers.mask,
            );
            Candidate {
                cam_k_from_cam,
                buffers,
                coverage: coverage(valid, ow, oh),
            }
        })
        .collect())
}

/// Unprojects the frame's depth into `cloud`: at the source size with the source K, at the
/// output size with the output K, or at any other size (a model's own) with K scaled to it and
/// the colours resampled to it.
fn fill_cloud(
    cloud: &mut Surface,
    frame: &Frame,
    image: &Rgb8,
    source_out: &Rgb8,
    depth: &DepthMap,
    (ow, oh): (u32, u32),
) -> Result<()> {
    let (dw, dh) = (depth.width, depth.height);
    if (dw, dh) == (frame.width, frame.height) {
        cloud.fill_from_depth(&depth.depth_m, &image.data, dw, dh, &frame.k);
    } else if (dw, dh) == (ow, oh) {
        let k_out = frame.k.scaled(frame.width, frame.height, ow, oh);
        cloud.fill_from_depth(&depth.depth_m, &source_out.data, dw, dh, &k_out);
    } else if dw > 0 && dh > 0 {
        let k_depth = frame.k.scaled(frame.width, frame.height, dw, dh);
        let colours = resize_rgb(image, dw, dh);
        cloud.fill_from_depth(&depth.depth_m, &colours.data, dw, dh, &k_depth);
    } else {
        return Err(Error::Geometry {
            frame_id: frame.id.clone(),
            msg: format!("depth is {dw}x{dh}, expected a non-empty map"),
        });
    }
    Ok(())
}

/// Draws candidates until `views` reach the minimum coverage (in draw order) or the attempts
/// run out (`None`; every buffer is then recycled). Running out of memory is an error.
fn select_views(
    plan: &Plan<'_>,
    frame: &Frame,
    cloud: &Surface,
    k_out: &Intrinsics,
) -> Result<Option<Vec<Candidate>>> {
    let cfg = &plan.config;
    let views = cfg.views as usize;
    let mut rng = frame_rng(cfg.seed, &frame.id);
    let mut kept: Vec<Candidate> = Vec::with_capacity(views);
    // Buffers of rejected candidates are reused by the next ones (the splat writes every byte).
    let mut spare: Vec<ViewBuffers> = Vec::new();
    let mut attempts = 0u32;
    while kept.len() < views && attempts < cfg.max_attempts {
        let batch = ((views - kept.len()) as u32).min(cfg.max_attempts - attempts);
        let deltas = (0..batch).map(|_| cfg.bounds.sample(&mut rng)).collect();
        attempts += batch;
        let rendered = render_candidates(plan, cloud, k_out, deltas, &mut spare)?;
        for c in rendered {
            if f64::from(c.coverage) >= cfg.min_coverage && kept.len() < views {
                kept.push(c);
            } else {
                spare.push(c.buffers);
            }
        }
    }
    for b in spare {
        plan.buffers.recycle_view(b);
    }
    if kept.len() < views {
        for c in kept {
            plan.buffers.recycle_view(c.buffers);
        }
        return Ok(None);
    }
    Ok(Some(kept))
}

/// A copy of a frame's action values, or [`Error::OutOfMemory`] instead of an abort.
fn try_clone(values: &[f32], id: &str) -> Result<Vec<f32>> {
    let mut v = Vec::new();
    v.try_reserve_exact(values.len())
        .map_err(|_| Error::OutOfMemory {
            what: format!("frame {id}'s actions"),
            bytes: 4 * values.len() as u64,
        })?;
    v.extend_from_slice(values);
    Ok(v)
}
