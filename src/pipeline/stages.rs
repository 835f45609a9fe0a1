//! The threads of a run, and nothing else: per-frame work is in `render.rs`, shard writing in
//! `writer.rs`.
//!
//! ```text
//!  geometry thread ──(Prepared, bounded: prepared_queue)──▶ render stage (this thread +
//!  decode + depth/model          worker pool; OrderedWindow of render_window frames)
//!                                                   │ FrameOutcome, in manifest order
//!                                                   ▼ (bounded: writer_queue)
//!                              writer thread (ShardWriter per shard)
//!                                                   │ PendingShard + ShardWritten
//!                                                   ▼ (bounded: sync_queue shards)
//!                              syncer thread (fsync + rename, progress.shard_done)
//! ```
//!
//! A stage that fails stops sending; the stage after it sees its channel close and stops
//! without an error of its own, and a stage before it sees its sends fail and stops too.
//! **Error order** when several stages report something (the first of these wins):
//! 1. a panic of the syncer thread (a bug);
//! 2. the render stage's error — which includes the geometry stage's errors, forwarded in
//!    manifest order, and `--fail-fast` — because it is the root cause whenever it happens;
//! 3. a panic of the writer thread, then the writer's error (e.g. the disk is full);
//! 4. the syncer's error (a failed fsync or rename).

use super::plan::Plan;
use super::render::{FrameOutcome, Prepared, render_frame};
use super::writer::{ShardWriter, ShardWritten};
use crate::bank::shard::PendingShard;
use crate::error::{Error, Result};
use crate::geometry::GeometrySource;
use crate::imageio::Rgb8;
use crate::input::Frame;
use crate::input::decode::FrameDecoder;
use crate::progress::Progress;
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, channel, sync_channel};
use std::time::Instant;

/// What the stages did.
pub(crate) struct StagesOutput {
    /// The shards written, in the order the syncer committed them.
    pub written: Vec<ShardWritten>,
    /// Seconds spent inside the geometry source.
    pub geometry_s: f64,
}

/// Runs the stages over the shards `todo` (in order).
pub(crate) fn run_stages(
    plan: &Plan<'_>,
    todo: &[usize],
    geometry: &dyn GeometrySource,
    progress: &dyn Progress,
) -> Result<StagesOutput> {
    let pool = plan.budget.worker_pool()?;
    let frames: Vec<&Frame> = todo.iter().flat_map(|&s| plan.shard_frames(s)).collect();
    let geometry_ns = AtomicU64::new(0);
    let (frame_tx, frame_rx) = sync_channel::<FrameOutcome>(plan.budget.writer_queue);
    let (shard_tx, shard_rx) = sync_channel::<(PendingShard, ShardWritten)>(plan.budget.sync_queue);
    let (prep_tx, prep_rx) = sync_channel::<Result<Prepared>>(plan.budget.prepared_queue);
    let written = std::thread::scope(|scope| -> Result<Vec<ShardWritten>> {
        let writer = scope.spawn(|| write_stage(plan, todo, frame_rx, shard_tx));
        let syncer = scope.spawn(|| sync_stage(shard_rx, progress));
        let geometry_ns = &geometry_ns;
        let frames_ref = &frames;
        scope.spawn(move || {
            geometry_stage(plan, frames_ref, geometry, progress, geometry_ns, prep_tx)
        });
        let rendered = pool
            .in_place_scope(|sc| render_stage(plan, &frames, &prep_rx, &frame_tx, progress, sc));
        drop(frame_tx);
        drop(prep_rx);
        let writer = writer.join();
        let syncer = syncer.join();
        // The documented error order (module doc).
        let synced = syncer.map_err(|_| Error::Internal("the syncer thread panicked".into()))?;
        rendered?;
        writer.map_err(|_| Error::Internal("the writer thread panicked".into()))??;
        synced
    })?;
    Ok(StagesOutput {
        written,
        geometry_s: geometry_ns.load(Ordering::Relaxed) as f64 / 1e9,
    })
}

/// Stage 1 (own thread): decodes frames and gets their geometry, in manifest order, in chunks
/// of [`super::plan::Budget::geometry_chunk`]. A model runs here, overlapping the rendering of
/// earlier frames. Decoding is here, not on the workers: this thread is otherwise idle while
/// depth files are read, and one thread decodes faster than a task's writer can write
/// (docs/PERFORMANCE.md). The first error is sent on and ends the stage.
fn geometry_stage(
    plan: &Plan<'_>,
    frames: &[&Frame],
    geometry: &dyn GeometrySource,
    progress: &dyn Progress,
    geometry_ns: &AtomicU64,
    out: SyncSender<Result<Prepared>>,
) {
    let out_size = (plan.out_w, plan.out_h);
    let mut decoder = FrameDecoder::new();
    for chunk in frames.chunks(plan.budget.geometry_chunk) {
        let images: Result<Vec<Rgb8>> = chunk.iter().map(|f| decoder.decode(f)).collect();
        let images = match images {
            Ok(i) => i,
            Err(e) => {
                let _ = out.send(Err(e));
                return;
            }
        };
        let items: Vec<(&Frame, &Rgb8)> = chunk.iter().copied().zip(images.iter()).collect();
        let t0 = Instant::now();
        let depths = match geometry.metric_depth_batch(&items, out_size) {
            Ok(d) => d,
            Err(e) => {
                let _ = out.send(Err(e));
                return;
            }
        };
        geometry_ns.fetch_add(t0.elapsed().as_nanos() as u64, Ordering::Relaxed);
        progress.geometry_done(chunk.len() as u64);
        for (image, depth) in images.into_iter().zip(depths) {
            if out.send(Ok(Prepared { image, depth })).is_err() {
                return; // the render stage stopped; its error is reported
            }
        }
    }
}

/// Frames rendered out of order, released in manifest order.
struct OrderedWindow {
    /// Finished frames not yet forwarded, by position.
    ready: BTreeMap<usize, Result<FrameOutcome>>,
    /// Position of the next frame to forward.
    next: usize,
    /// Where workers report finished frames.
    done_rx: Receiver<(usize, Result<FrameOutcome>)>,
}

impl OrderedWindow {
    /// Waits for one more finished frame.
    fn wait_one(&mut self) -> Result<()> {
        let (pos, r) = self
            .done_rx
            .recv()
            .map_err(|_| Error::Internal("a frame was not rendered".into()))?;
        self.ready.insert(pos, r);
        Ok(())
    }

    /// Forwards the finished frames that are next in order; `Ok(false)` when the writer has
    /// stopped (its error is reported by [`run_stages`]).
    fn forward(&mut self, fail_fast: bool, to: &SyncSender<FrameOutcome>) -> Result<bool> {
        while let Some(r) = self.ready.remove(&self.next) {
            let outcome = r?;
            if let (true, FrameOutcome::Failed(ff)) = (fail_fast, &outcome) {
                return Err(Error::FrameFailed {
                    frame_id: ff.id.clone(),
                    reason: ff.reason.clone(),
                });
            }
            if to.send(outcome).is_err() {
                return Ok(false);
            }
            self.next += 1;
        }
        Ok(true)
    }
}

/// Stage 2 (the calling thread, rendering on the pool): each frame is rendered as soon as its
/// geometry arrives, at most `render_window` frames at once, and they reach the writer in
/// manifest order.
fn render_stage<'s>(
    plan: &'s Plan<'s>,
    frames: &[&'s Frame],
    prepared: &Receiver<Result<Prepared>>,
    to_writer: &SyncSender<FrameOutcome>,
    progress: &'s dyn Progress,
    sc: &rayon::Scope<'s>,
) -> Result<()> {
    let (done_tx, done_rx) = channel::<(usize, Result<FrameOutcome>)>();
    let mut window = OrderedWindow {
        ready: BTreeMap::new(),
        next: 0,
        done_rx,
    };
    let fail_fast = plan.opts.fail_fast;
    for (pos, &frame) in frames.iter().enumerate() {
        while pos - window.next >= plan.budget.render_window {
            window.wait_one()?;
            if !window.forward(fail_fast, to_writer)? {
                return Ok(());
            }
        }
        let p = match prepared.recv() {
            Ok(Ok(p)) => p,
            Ok(Err(e)) => return Err(e),
            Err(_) => return Err(Error::Internal("the geometry stage stopped early".into())),
        };
        let done_tx = done_tx.clone();
        sc.spawn(move |_| {
            let r = render_frame(plan, frame, p);
            report_frame(&r, plan.config.views, progress);
            let _ = done_tx.send((pos, r));
        });
    }
    while window.next < frames.len() {
        window.wait_one()?;
        if !window.forward(fail_fast, to_writer)? {
            return Ok(());
        }
    }
    Ok(())
}

fn report_frame(r: &Result<FrameOutcome>, views: u32, progress: &dyn Progress) {
    match r {
        Ok(FrameOutcome::Written(_)) => progress.frame_done(u64::from(views), false),
        Ok(FrameOutcome::Failed(ff)) => {
            progress.frame_done(0, true);
            progress.note(&format!("frame {} failed: {}", ff.id, ff.reason));
        }
        Err(_) => {}
    }
}

/// Stage 3 (own thread): writes the shards `todo` from the frames arriving in manifest order
/// and hands each finished one to the syncer. Returns early (no error) when the render stage
/// stops sending; the shard in progress is then removed.
fn write_stage(
    plan: &Plan<'_>,
    todo: &[usize],
    frames: Receiver<FrameOutcome>,
    syncer: SyncSender<(PendingShard, ShardWritten)>,
) -> Result<()> {
    for &s in todo {
        let mut shard = ShardWriter::begin(plan, s)?;
        for _ in 0..shard.expected_frames() {
            let Ok(outcome) = frames.recv() else {
                return Ok(()); // dropping `shard` removes the partial file
            };
            shard.push(outcome)?;
        }
        if syncer.send(shard.finish()?).is_err() {
            return Ok(()); // the syncer failed; its error is reported
        }
    }
    Ok(())
}

/// Stage 4 (own thread): makes finished shards durable and renames them.
fn sync_stage(
    shards: Receiver<(PendingShard, ShardWritten)>,
    progress: &dyn Progress,
) -> Result<Vec<ShardWritten>> {
    let mut done = Vec::new();
    for (pending, info) in shards {
        pending.commit()?;
        progress.shard_done(&info.file, info.frames, false);
        done.push(info);
    }
    Ok(done)
}
