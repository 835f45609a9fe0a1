//! `generate`: the pipeline from a dataset to a bank.
//!
//! Four stages overlap: a geometry thread decodes frames' images and gets their metric depth
//! (depth files, read in parallel, or the model); frames are rendered in parallel on the pool (and a
//! frame's candidate views in parallel too), a bounded window of them at a time; a writer
//! thread receives them in manifest order and streams each shard to its temporary file; a
//! syncer thread makes finished shards durable and renames them while the next one is
//! written. Memory is bounded by the window, not by the dataset (docs/SCALING.md).
//!
//! Output bytes depend only on the input and the [`BankConfig`], never on thread count,
//! partitioning or scheduling: a frame's randomness is [`crate::perturb::frame_rng`]`(seed, id)`,
//! and view selection takes, in draw order, the first `views` candidates whose coverage reaches
//! the minimum.

use crate::bank::index::{FailedFrame, build_index_with_hashes, shards_present};
use crate::bank::shard::{
    PendingShard, ShardStream, TensorData, f32_bytes, f64_bytes, write_shard_unsynced,
};
use crate::bank::{BankIndex, read_shard_header};
use crate::camera::Intrinsics;
use crate::config::BankConfig;
use crate::dataset::{Dataset, Frame, LoadOptions};
use crate::error::{Error, Result};
use crate::geometry::GeometrySource;
use crate::imageio::{Rgb8, read_rgb, resize_rgb};
use crate::perturb::{PerturbationBounds, frame_rng};
use crate::progress::Progress;
use crate::schema::{self, ShardDims, meta, tensor};
use crate::splat::{PointCloud, SplatScratch, coverage, splat_view};
use nalgebra::Matrix4;
use rayon::prelude::*;
use serde::Serialize;
use std::borrow::Cow;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Reason recorded for a frame that never reached enough covered views.
pub const REASON_COVERAGE: &str = "coverage";
/// Reason recorded for a frame without any valid geometry.
pub const REASON_NO_GEOMETRY: &str = "no geometry";

/// Which shards this process makes: those with `s mod count == index`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct Partition {
    pub index: usize,
    pub count: usize,
}

impl Partition {
    /// The whole bank.
    pub const ALL: Partition = Partition { index: 0, count: 1 };

    /// Parses `I/N` (0 ≤ I < N).
    pub fn parse(s: &str) -> Result<Partition, String> {
        if let Some(n) = s.strip_prefix("slurm/") {
            return Partition::from_slurm_with_count(n, |k| std::env::var(k).ok());
        }
        let (i, n) = s
            .split_once('/')
            .ok_or_else(|| format!("--partition must be I/N (e.g. 0/4) or `slurm`, got `{s}`"))?;
        let index: usize = i
            .trim()
            .parse()
            .map_err(|_| format!("--partition: bad index `{i}`"))?;
        let count: usize = n
            .trim()
            .parse()
            .map_err(|_| format!("--partition: bad count `{n}`"))?;
        if count == 0 || index >= count {
            return Err(format!("--partition {s}: need 0 ≤ I < N"));
        }
        Ok(Partition { index, count })
    }

    /// From Slurm's job-array variables: `SLURM_ARRAY_TASK_ID` (minus `SLURM_ARRAY_TASK_MIN`
    /// when set) of `SLURM_ARRAY_TASK_COUNT`.
    pub fn from_slurm(get: impl Fn(&str) -> Option<String>) -> Result<Partition, String> {
        let num = |key: &str| -> Result<Option<usize>, String> {
            match get(key) {
                None => Ok(None),
                Some(v) => v
                    .trim()
                    .parse()
                    .map(Some)
                    .map_err(|_| format!("{key}=`{v}` is not a number")),
            }
        };
        let id = num("SLURM_ARRAY_TASK_ID")?.ok_or(
            "--partition slurm: SLURM_ARRAY_TASK_ID is not set (not inside a Slurm job array?)",
        )?;
        let count = num("SLURM_ARRAY_TASK_COUNT")?
            .ok_or("--partition slurm: SLURM_ARRAY_TASK_COUNT is not set")?;
        let min = num("SLURM_ARRAY_TASK_MIN")?.unwrap_or(0);
        let index = id
            .checked_sub(min)
            .ok_or("--partition slurm: SLURM_ARRAY_TASK_ID < SLURM_ARRAY_TASK_MIN")?;
        if count == 0 || index >= count {
            return Err(format!(
                "--partition slurm: task {index} of {count} is out of range (array must be contiguous)"
            ));
        }
        Ok(Partition { index, count })
    }

    /// `slurm/N`: index = `SLURM_ARRAY_TASK_ID` as is, count = N. Unlike `slurm`, this stays
    /// right when one task of an array is resubmitted on its own (`sbatch --array=1`), where
    /// Slurm's own task count and minimum describe the resubmission, not the original array.
    pub fn from_slurm_with_count(
        n: &str,
        get: impl Fn(&str) -> Option<String>,
    ) -> Result<Partition, String> {
        let count: usize = n
            .trim()
            .parse()
            .map_err(|_| format!("--partition slurm/N: bad count `{n}`"))?;
        let id = get("SLURM_ARRAY_TASK_ID").ok_or(
            "--partition slurm/N: SLURM_ARRAY_TASK_ID is not set (not inside a Slurm job array?)",
        )?;
        let index: usize = id
            .trim()
            .parse()
            .map_err(|_| format!("SLURM_ARRAY_TASK_ID=`{id}` is not a number"))?;
        if count == 0 || index >= count {
            return Err(format!(
                "--partition slurm/{count}: task {index} is out of range"
            ));
        }
        Ok(Partition { index, count })
    }

    /// Whether shard `s` belongs to this partition.
    pub fn owns(&self, s: usize) -> bool {
        s % self.count == self.index
    }
}

/// Settings of a `generate` run.
#[derive(Clone, Debug)]
pub struct GenerateOptions {
    pub dataset: PathBuf,
    pub out: PathBuf,
    pub bounds: PerturbationBounds,
    pub views: u32,
    pub min_coverage: f64,
    pub max_attempts: u32,
    pub seed: u64,
    pub frames_per_shard: u32,
    /// `(W, H)` to render at.
    pub resize: Option<(u32, u32)>,
    pub partition: Partition,
    /// Worker threads for rendering; 0 = chosen from the cores (see [`worker_threads`]).
    pub threads: usize,
    pub overwrite: bool,
    pub fail_fast: bool,
    pub strict_manifest: bool,
}

impl GenerateOptions {
    /// Defaults of the CLI for a dataset and output directory.
    pub fn new(dataset: impl Into<PathBuf>, out: impl Into<PathBuf>) -> Self {
        GenerateOptions {
            dataset: dataset.into(),
            out: out.into(),
            bounds: PerturbationBounds::default(),
            views: 10,
            min_coverage: 0.6,
            max_attempts: 100,
            seed: 0,
            frames_per_shard: 16,
            resize: None,
            partition: Partition::ALL,
            threads: 0,
            overwrite: false,
            fail_fast: false,
            strict_manifest: false,
        }
    }

    /// Checks every setting (usage errors).
    pub fn validate(&self) -> Result<()> {
        self.bounds.validate().map_err(Error::Config)?;
        if self.views == 0 {
            return Err(Error::Config("--views must be at least 1".into()));
        }
        if !(0.0..=1.0).contains(&self.min_coverage) {
            return Err(Error::Config(format!(
                "--min-coverage must be in [0, 1], got {}",
                self.min_coverage
            )));
        }
        if self.max_attempts < self.views {
            return Err(Error::Config(format!(
                "--max-attempts ({}) must be at least --views ({})",
                self.max_attempts, self.views
            )));
        }
        if self.frames_per_shard == 0 {
            return Err(Error::Config(
                "--frames-per-shard must be at least 1".into(),
            ));
        }
        if let Some((w, h)) = self.resize
            && (w == 0 || h == 0)
        {
            return Err(Error::Config(format!(
                "--resize must be WxH with W, H ≥ 1, got {w}x{h}"
            )));
        }
        Ok(())
    }
}

/// What a `generate` run did (also printed as `--json`).
#[derive(Clone, Debug, Serialize)]
pub struct GenerateSummary {
    /// `ok`, or `some_failed` when frames failed (exit code 3).
    pub status: &'static str,
    pub out: PathBuf,
    pub partition: String,
    pub manifest_frames: usize,
    pub shards_in_partition: usize,
    pub shards_written: usize,
    pub shards_kept: usize,
    pub frames_processed: usize,
    pub frames_written: usize,
    pub frames_failed: usize,
    pub failed: Vec<FailedFrame>,
    pub views_written: u64,
    pub bytes_written: u64,
    pub index_written: bool,
    pub elapsed_s: f64,
    pub frames_per_s: f64,
    pub views_per_s: f64,
    /// Seconds spent inside the geometry source (depth-file reads, or model inference and
    /// post-processing), on its own thread, overlapping the rest.
    pub geometry_s: f64,
    /// Worker threads used (see [`worker_threads`]).
    pub worker_threads: usize,
}

/// A frame's finished views.
struct FrameViews {
    frame_index: usize,
    source_image: Vec<u8>,
    /// One RGB buffer per kept view (written without concatenating).
    views: Vec<Vec<u8>>,
    /// One 0/1 mask buffer per kept view.
    masks: Vec<Vec<u8>>,
    coverage: Vec<f32>,
    cam_k_from_cam: Vec<Matrix4<f64>>,
    cam_k_from_robot: Vec<Matrix4<f64>>,
    cam_from_robot: Matrix4<f64>,
    intrinsics: Intrinsics,
}

enum FrameOutcome {
    Written(Box<FrameViews>),
    Failed(FailedFrame),
}

/// What the writer reports of one shard.
struct ShardWritten {
    file: String,
    sha256: String,
    frames: usize,
    views: u64,
    bytes: u64,
    failures: Vec<FailedFrame>,
}

/// The checked plan of a run.
struct Plan<'a> {
    opts: &'a GenerateOptions,
    dataset: Dataset,
    config: BankConfig,
    out_w: u32,
    out_h: u32,
    /// View buffers, H·W·3 bytes.
    rgb_buffers: Pool<Vec<u8>>,
    /// Mask buffers, H·W bytes.
    mask_buffers: Pool<Vec<u8>>,
    clouds: Pool<PointCloud>,
}

/// Things recycled across frames instead of allocated anew: image and mask buffers (handed back
/// by the writer) and point clouds. After the first frames a run allocates no more of them, so
/// its peak RSS does not depend on how long it runs, and recycled buffers need neither zeroing
/// nor fresh pages (the splat writes every byte).
struct Pool<T> {
    free: std::sync::Mutex<Vec<T>>,
    /// Items kept at most (more are dropped).
    cap: usize,
}

impl<T> Pool<T> {
    fn new(cap: usize) -> Self {
        Pool {
            free: std::sync::Mutex::new(Vec::new()),
            cap,
        }
    }

    /// A recycled item, or `make()`.
    fn take_or(&self, make: impl FnOnce() -> T) -> T {
        let recycled = self.free.lock().ok().and_then(|mut f| f.pop());
        recycled.unwrap_or_else(make)
    }

    /// Gives an item back.
    fn put(&self, item: T) {
        if let Ok(mut f) = self.free.lock()
            && f.len() < self.cap
        {
            f.push(item);
        }
    }
}

/// A cloud taken from the plan's pool, given back when dropped.
struct PooledCloud<'a> {
    cloud: PointCloud,
    pool: &'a Pool<PointCloud>,
}

impl std::ops::Deref for PooledCloud<'_> {
    type Target = PointCloud;
    fn deref(&self) -> &PointCloud {
        &self.cloud
    }
}

impl std::ops::DerefMut for PooledCloud<'_> {
    fn deref_mut(&mut self) -> &mut PointCloud {
        &mut self.cloud
    }
}

impl Drop for PooledCloud<'_> {
    fn drop(&mut self) {
        self.pool.put(std::mem::take(&mut self.cloud));
    }
}

/// The worker threads of a run: `requested`, or for 0 one per core (of [`available_cores`]),
/// less one when the bank keeps at least half the source's pixels. The writer thread hashes and
/// writes everything the workers render: at full size that is about a core's work, and on
/// 2 cores one worker plus the writer is ~10 % faster than two workers plus the writer; when
/// `--resize` shrinks the output, rendering dominates and every core renders (two workers are
/// 15–25 % faster there). On big machines one core more or less does not matter.
pub fn worker_threads(
    requested: usize,
    cores: usize,
    out_pixels: u64,
    source_pixels: u64,
) -> usize {
    if requested > 0 {
        return requested;
    }
    if 2 * out_pixels >= source_pixels {
        cores.saturating_sub(1).max(1)
    } else {
        cores.max(1)
    }
}

/// The cores this process may use: `SLURM_CPUS_PER_TASK` inside a Slurm job (which need not
/// bind the task to its CPUs), else the cores it can see.
pub fn available_cores() -> usize {
    let slurm = std::env::var("SLURM_JOB_ID")
        .ok()
        .and_then(|_| std::env::var("SLURM_CPUS_PER_TASK").ok())
        .and_then(|c| c.trim().parse::<usize>().ok())
        .filter(|&c| c > 0);
    slurm.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}

/// Runs `generate`. Frames that fail (coverage, no geometry) are recorded and skipped; bad
/// input is an error that leaves no shard of the affected range under its final name.
pub fn generate(
    opts: &GenerateOptions,
    geometry: &dyn GeometrySource,
    progress: &dyn Progress,
) -> Result<GenerateSummary> {
    let started = Instant::now();
    opts.validate()?;
    let dataset = Dataset::load(
        &opts.dataset,
        LoadOptions {
            strict: opts.strict_manifest,
        },
    )?;
    let (out_w, out_h) = output_size(&dataset, opts.resize)?;
    let config = BankConfig {
        format: schema::FORMAT.to_string(),
        dataset_sha256: dataset.digest.clone(),
        views: opts.views,
        min_coverage: opts.min_coverage,
        max_attempts: opts.max_attempts,
        bounds: opts.bounds,
        seed: opts.seed,
        frames_per_shard: opts.frames_per_shard,
        resize: opts.resize.map(|(w, h)| [w, h]),
        geometry: geometry.describe(),
    };
    let fps = opts.frames_per_shard as usize;
    // Frames in flight (render window, writer queue, the writer's own) with their candidates'
    // buffers, plus a shard's masks, which wait for the end of the shard.
    let source_pixels = dataset
        .frames
        .iter()
        .map(|f| u64::from(f.width) * u64::from(f.height))
        .max()
        .unwrap_or(0);
    let threads = worker_threads(
        opts.threads,
        available_cores(),
        u64::from(out_w) * u64::from(out_h),
        source_pixels,
    );
    let in_flight = (threads + 8) * (opts.views as usize + 2);
    let plan = Plan {
        opts,
        dataset,
        config,
        out_w,
        out_h,
        rgb_buffers: Pool::new(in_flight),
        mask_buffers: Pool::new(in_flight + fps * opts.views as usize),
        clouds: Pool::new(64),
    };
    let n_frames = plan.dataset.frames.len();
    let n_shards = n_frames.div_ceil(fps);
    let mine: Vec<usize> = (0..n_shards).filter(|&s| opts.partition.owns(s)).collect();

    prepare_out_dir(&plan, &mine)?;
    let mut kept = Vec::new();
    let mut todo = Vec::new();
    for &s in &mine {
        if shard_is_complete(&plan.out(), s, &plan.config) {
            kept.push(s);
        } else {
            todo.push(s);
        }
    }
    // Check, before any work, that every frame to process can be read.
    for &s in &todo {
        for frame in &plan.dataset.frames[s * fps..((s + 1) * fps).min(n_frames)] {
            geometry.check_frame(frame)?;
            for p in std::iter::once(&frame.image).chain(frame.depth.as_ref()) {
                if !p.is_file() {
                    return Err(Error::Frame {
                        frame_id: frame.id.clone(),
                        msg: format!("manifest line {}: file not found", frame.line),
                        path: p.clone(),
                    });
                }
            }
        }
    }

    let mut failed: Vec<FailedFrame> = Vec::new();
    let mut kept_frames = 0usize;
    for &s in &kept {
        let path = plan.out().join(schema::shard_file_name(s));
        let header = read_shard_header(&path)?;
        let f: Vec<FailedFrame> =
            serde_json::from_str(header.meta(&path, meta::FAILED)?).unwrap_or_default();
        kept_frames += header
            .tensors
            .get(tensor::FRAME_INDEX)
            .map_or(0, |t| t.shape[0]);
        failed.extend(f);
        progress.shard_done(&schema::shard_file_name(s), 0, true);
    }

    let frames_todo: usize = todo
        .iter()
        .map(|&s| ((s + 1) * fps).min(n_frames) - s * fps)
        .sum();
    progress.start(frames_todo as u64);

    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| Error::Config(format!("cannot start {threads} threads ({e})")))?;

    // Rendered frames go to the writer one by one, in manifest order; a small bound keeps memory
    // flat. Finished shards go to the syncer, which makes them durable and renames them while the
    // writer goes on with the next shard.
    let (tx, rx) = std::sync::mpsc::sync_channel::<FrameOutcome>(1);
    let (stx, srx) = std::sync::mpsc::channel::<(PendingShard, ShardWritten)>();
    let geometry_ns = std::sync::atomic::AtomicU64::new(0);
    let geometry_ns_ref = &geometry_ns;
    let todo_frames: Vec<&Frame> = todo
        .iter()
        .flat_map(|&s| &plan.dataset.frames[s * fps..((s + 1) * fps).min(n_frames)])
        .collect();
    let todo_frames = &todo_frames;
    let written = std::thread::scope(|scope| -> Result<Vec<ShardWritten>> {
        let plan_ref = &plan;
        let todo_ref = &todo;
        let writer = scope.spawn(move || write_stage(plan_ref, todo_ref, rx, stx));
        let syncer = scope.spawn(move || -> Result<Vec<ShardWritten>> {
            let mut done = Vec::new();
            for (pending, info) in srx {
                pending.commit()?;
                progress.shard_done(&info.file, info.frames, false);
                done.push(info);
            }
            Ok(done)
        });
        // Stage 1 (own thread): decode frames and get their geometry, in manifest order, in
        // chunks of the geometry source's batch size. A model runs here, overlapping
        // the rendering of earlier frames. The bounded channel keeps memory bounded.
        let chunk = geometry
            .batch_size()
            .max(2 * pool.current_num_threads())
            .max(1);
        let (ptx, prx) = std::sync::mpsc::sync_channel::<Result<Prepared>>(2 * chunk);
        let out_size = (plan.out_w, plan.out_h);
        scope.spawn(move || {
            for frames in todo_frames.chunks(chunk) {
                // On this thread, not on the workers: it is otherwise idle while depth files are
                // read (a model is another matter, but its cost dwarfs the decoding), and one
                // thread decodes faster than a task's writer can write (docs/PERFORMANCE.md).
                let decoded: Vec<Result<Rgb8>> = frames.iter().map(|f| decode_frame(f)).collect();
                let mut images = Vec::with_capacity(frames.len());
                for d in decoded {
                    match d {
                        Ok(img) => images.push(img),
                        Err(e) => {
                            let _ = ptx.send(Err(e));
                            return;
                        }
                    }
                }
                let items: Vec<(&Frame, &Rgb8)> =
                    frames.iter().copied().zip(images.iter()).collect();
                let t0 = Instant::now();
                let depths = match geometry.metric_depth_batch(&items, out_size) {
                    Ok(d) => d,
                    Err(e) => {
                        let _ = ptx.send(Err(e));
                        return;
                    }
                };
                geometry_ns_ref.fetch_add(
                    t0.elapsed().as_nanos() as u64,
                    std::sync::atomic::Ordering::Relaxed,
                );
                progress.geometry_done(frames.len() as u64);
                for (image, depth) in images.into_iter().zip(depths) {
                    if ptx.send(Ok(Prepared { image, depth })).is_err() {
                        return; // the render stage stopped; its error is reported
                    }
                }
            }
        });
        // Stage 2 (this thread, parallel on the pool): each frame is rendered as soon as its
        // geometry arrives, so the model (stage 1) and rendering overlap frame by frame; at most
        // `window` frames are in flight, and they reach the writer (stage 3) in manifest order.
        let total = todo_frames.len();
        // Enough frames to keep every thread busy (a frame's candidate views also run in
        // parallel), and never more than two shards' worth.
        let window = (pool.current_num_threads() + 1).min(2 * fps).max(2);
        let compute = || -> Result<()> {
            let (dtx, drx) = std::sync::mpsc::channel::<(usize, Result<FrameOutcome>)>();
            let mut ready: BTreeMap<usize, Result<FrameOutcome>> = BTreeMap::new();
            let mut next = 0usize;
            // Forwards finished frames in order; false when the writer has stopped.
            let forward = |ready: &mut BTreeMap<usize, Result<FrameOutcome>>,
                           next: &mut usize|
             -> Result<bool> {
                while let Some(r) = ready.remove(next) {
                    let o = r?;
                    if let (true, FrameOutcome::Failed(ff)) = (opts.fail_fast, &o) {
                        return Err(Error::FrameFailed {
                            frame_id: ff.id.clone(),
                            reason: ff.reason.clone(),
                        });
                    }
                    if tx.send(o).is_err() {
                        return Ok(false); // the writer failed; its error is reported below
                    }
                    *next += 1;
                }
                Ok(true)
            };
            let wait_one = |ready: &mut BTreeMap<usize, Result<FrameOutcome>>| -> Result<()> {
                let (i, r) = drx
                    .recv()
                    .map_err(|_| Error::Internal("a frame was not rendered".into()))?;
                ready.insert(i, r);
                Ok(())
            };
            let plan_ref = &plan;
            pool.in_place_scope(|sc| -> Result<()> {
                for (pos, &f) in todo_frames.iter().enumerate() {
                    while pos - next >= window {
                        wait_one(&mut ready)?;
                        if !forward(&mut ready, &mut next)? {
                            return Ok(());
                        }
                    }
                    let p = match prx.recv() {
                        Ok(Ok(p)) => p,
                        Ok(Err(e)) => return Err(e),
                        Err(_) => {
                            return Err(Error::Internal("the geometry stage stopped early".into()));
                        }
                    };
                    let dtx = dtx.clone();
                    sc.spawn(move |_| {
                        let r = render_frame(plan_ref, f, p);
                        match &r {
                            Ok(FrameOutcome::Written(_)) => {
                                progress.frame_done(u64::from(opts.views), false)
                            }
                            Ok(FrameOutcome::Failed(ff)) => {
                                progress.frame_done(0, true);
                                progress.note(&format!("frame {} failed: {}", ff.id, ff.reason));
                            }
                            Err(_) => {}
                        }
                        let _ = dtx.send((pos, r));
                    });
                }
                while next < total {
                    wait_one(&mut ready)?;
                    if !forward(&mut ready, &mut next)? {
                        return Ok(());
                    }
                }
                Ok(())
            })
        };
        let computed = compute();
        drop(tx);
        drop(prx);
        let done = writer
            .join()
            .map_err(|_| Error::Internal("the writer thread panicked".into()));
        let synced = syncer
            .join()
            .map_err(|_| Error::Internal("the syncer thread panicked".into()))?;
        computed?;
        done??;
        synced
    })?;
    progress.finish();

    let mut frames_written = kept_frames;
    let (mut views_written, mut bytes_written) = (0u64, 0u64);
    for ShardWritten {
        frames,
        views,
        bytes,
        failures,
        ..
    } in &written
    {
        frames_written += frames;
        views_written += views;
        bytes_written += bytes;
        failed.extend(failures.iter().cloned());
    }
    failed.sort_by_key(|f| f.frame_index);

    // Write the index when this run covers the whole bank, or when every shard is now present
    // (the last partition to finish writes it; concurrent writers write identical bytes).
    let present = shards_present(&plan.out())?;
    let index_written = if present.len() == n_shards && (0..n_shards).all(|s| present.contains(&s))
    {
        let known: BTreeMap<String, (u64, String)> = written
            .iter()
            .map(|w| (w.file.clone(), (w.bytes, w.sha256.clone())))
            .collect();
        let idx: BankIndex = build_index_with_hashes(&plan.out(), false, &known)?;
        idx.write(&plan.out())?;
        true
    } else {
        false
    };

    let elapsed_s = started.elapsed().as_secs_f64();
    let frames_processed = frames_todo;
    Ok(GenerateSummary {
        status: if failed.is_empty() {
            "ok"
        } else {
            "some_failed"
        },
        out: opts.out.clone(),
        partition: format!("{}/{}", opts.partition.index, opts.partition.count),
        manifest_frames: n_frames,
        shards_in_partition: mine.len(),
        shards_written: written.len(),
        shards_kept: kept.len(),
        frames_processed,
        frames_written,
        frames_failed: failed.len(),
        failed,
        views_written,
        bytes_written,
        index_written,
        elapsed_s,
        frames_per_s: frames_processed as f64 / elapsed_s.max(1e-9),
        views_per_s: views_written as f64 / elapsed_s.max(1e-9),
        geometry_s: geometry_ns.load(std::sync::atomic::Ordering::Relaxed) as f64 / 1e9,
        worker_threads: threads,
    })
}

impl Plan<'_> {
    fn out(&self) -> PathBuf {
        self.opts.out.clone()
    }

    /// Gives an image or mask buffer back to its pool (other buffers are freed).
    fn recycle(&self, buf: Vec<u8>) {
        let n_pix = self.out_w as usize * self.out_h as usize;
        if buf.len() == 3 * n_pix {
            self.rgb_buffers.put(buf);
        } else if buf.len() == n_pix {
            self.mask_buffers.put(buf);
        }
    }

    /// An H·W·3 view buffer and an H·W mask buffer, with unspecified contents.
    fn view_buffers(&self) -> ViewBuffers {
        let n_pix = self.out_w as usize * self.out_h as usize;
        (
            self.rgb_buffers.take_or(|| vec![0u8; 3 * n_pix]),
            self.mask_buffers.take_or(|| vec![0u8; n_pix]),
        )
    }

    /// A point cloud (possibly recycled), given back when dropped.
    fn cloud(&self) -> PooledCloud<'_> {
        PooledCloud {
            cloud: self.clouds.take_or(PointCloud::default),
            pool: &self.clouds,
        }
    }
}

/// The bank's image size: `--resize`, or the one size all frames share.
fn output_size(dataset: &Dataset, resize: Option<(u32, u32)>) -> Result<(u32, u32)> {
    if let Some(r) = resize {
        return Ok(r);
    }
    let first = &dataset.frames[0];
    for f in &dataset.frames {
        if (f.width, f.height) != (first.width, first.height) {
            return Err(Error::Dataset {
                msg: format!(
                    "frames have different sizes ({} is {}x{} from camera `{}`, {} is {}x{} from camera `{}`); pass --resize WxH",
                    first.id,
                    first.width,
                    first.height,
                    first.camera,
                    f.id,
                    f.width,
                    f.height,
                    f.camera
                ),
                path: dataset.root.join("frames.jsonl"),
            });
        }
    }
    Ok((first.width, first.height))
}

/// Creates the output directory, refuses a bank of another config (unless `--overwrite`, which
/// removes it), and removes temporary files of this partition's shards left by killed runs.
fn prepare_out_dir(plan: &Plan<'_>, mine: &[usize]) -> Result<()> {
    let out = plan.out();
    std::fs::create_dir_all(&out).map_err(|e| Error::io("creating output directory", &out, e))?;
    let existing = existing_config(&out)?;
    if let Some((cfg, path)) = existing
        && cfg != plan.config
    {
        if !plan.opts.overwrite {
            return Err(Error::ConfigMismatch {
                path,
                diff: plan.config.diff(&cfg),
            });
        }
        for s in shards_present(&out)? {
            remove(&out.join(schema::shard_file_name(s)))?;
        }
        let index = out.join(schema::INDEX_FILE);
        if index.exists() {
            remove(&index)?;
        }
    }
    let rd = std::fs::read_dir(&out).map_err(|e| Error::io("listing output directory", &out, e))?;
    for entry in rd.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        if !schema::is_temp_file_name(&name) {
            continue;
        }
        let target = name
            .trim_start_matches('.')
            .split(".tmp-")
            .next()
            .unwrap_or("");
        let ours = match schema::parse_shard_file_name(target) {
            Some(s) => mine.contains(&s),
            None => target == schema::INDEX_FILE && plan.opts.partition.count == 1,
        };
        if ours {
            remove(&entry.path())?;
        }
    }
    Ok(())
}

fn remove(path: &Path) -> Result<()> {
    std::fs::remove_file(path).map_err(|e| Error::io("removing", path, e))
}

/// The config of a bank already in `out` (from `index.json`, else from its first shard).
fn existing_config(out: &Path) -> Result<Option<(BankConfig, PathBuf)>> {
    let index = out.join(schema::INDEX_FILE);
    if index.exists() {
        let text =
            std::fs::read_to_string(&index).map_err(|e| Error::io("reading index", &index, e))?;
        let v: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| Error::bank(&index, format!("bad index.json ({e})")))?;
        let cfg: BankConfig = serde_json::from_value(v.get("config").cloned().unwrap_or_default())
            .map_err(|e| Error::bank(&index, format!("index.json has no readable config ({e})")))?;
        return Ok(Some((cfg, index)));
    }
    for s in shards_present(out)? {
        let path = out.join(schema::shard_file_name(s));
        if let Ok(h) = read_shard_header(&path)
            && let Some(c) = h
                .metadata
                .get(meta::CONFIG)
                .and_then(|c| BankConfig::from_json(c).ok())
        {
            return Ok(Some((c, path)));
        }
    }
    Ok(None)
}

/// A shard already present is kept when its header is intact and its config matches.
fn shard_is_complete(out: &Path, s: usize, config: &BankConfig) -> bool {
    let path = out.join(schema::shard_file_name(s));
    match read_shard_header(&path) {
        Ok(h) => {
            h.metadata
                .get(meta::CONFIG)
                .and_then(|c| BankConfig::from_json(c).ok())
                .as_ref()
                == Some(config)
        }
        Err(_) => false,
    }
}

/// A decoded frame with its geometry.
struct Prepared {
    image: Rgb8,
    depth: crate::imageio::DepthMap,
}

/// Decodes a frame's image and checks its size against the camera.
fn decode_frame(frame: &Frame) -> Result<Rgb8> {
    let image = read_rgb(&frame.image).map_err(|msg| Error::Frame {
        frame_id: frame.id.clone(),
        msg,
        path: frame.image.clone(),
    })?;
    frame.check_size("image", (image.width, image.height), &frame.image)?;
    Ok(image)
}

thread_local! {
    /// Each render thread's z-buffer, kept across views and frames.
    static SCRATCH: std::cell::RefCell<SplatScratch> = std::cell::RefCell::new(SplatScratch::default());
}

/// Samples perturbations and renders one frame's views from its image and metric depth.
fn render_frame(plan: &Plan<'_>, frame: &Frame, prepared: Prepared) -> Result<FrameOutcome> {
    let Prepared { image, depth } = prepared;
    let (ow, oh) = (plan.out_w, plan.out_h);
    let k_out = frame.k.scaled(frame.width, frame.height, ow, oh);
    let (image, source_out) = if (image.width, image.height) == (ow, oh) {
        (None, image)
    } else {
        let resized = resize_rgb(&image, ow, oh);
        (Some(image), resized)
    };
    let mut cloud = plan.cloud();
    if (depth.width, depth.height) == (frame.width, frame.height) {
        cloud.fill_from_depth(
            &depth.depth_m,
            &image.as_ref().unwrap_or(&source_out).data,
            frame.width,
            frame.height,
            &frame.k,
        );
    } else if (depth.width, depth.height) == (ow, oh) {
        cloud.fill_from_depth(&depth.depth_m, &source_out.data, ow, oh, &k_out);
    } else if depth.width > 0 && depth.height > 0 {
        // Geometry at a third size (a model run at its own inference size): unproject at that
        // size with K scaled to it, colours resampled to it.
        let (dw, dh) = (depth.width, depth.height);
        let k_depth = frame.k.scaled(frame.width, frame.height, dw, dh);
        let colours = resize_rgb(image.as_ref().unwrap_or(&source_out), dw, dh);
        cloud.fill_from_depth(&depth.depth_m, &colours.data, dw, dh, &k_depth);
    } else {
        return Err(Error::Geometry {
            frame_id: frame.id.clone(),
            msg: format!(
                "depth is {}x{}, expected a non-empty map",
                depth.width, depth.height
            ),
        });
    }
    drop((image, depth));
    let failed = |reason: &str| {
        Ok(FrameOutcome::Failed(FailedFrame {
            id: frame.id.clone(),
            frame_index: frame.index,
            reason: reason.to_string(),
        }))
    };
    if cloud.is_empty() {
        return failed(REASON_NO_GEOMETRY);
    }
    let cfg = &plan.config;
    let views = cfg.views as usize;
    let mut rng = frame_rng(cfg.seed, &frame.id);
    let mut kept: Vec<RenderedView> = Vec::with_capacity(views);
    // Buffers of rejected candidates are reused by the next ones (the splat writes every byte).
    let mut spare: Vec<ViewBuffers> = Vec::new();
    let mut attempts = 0u32;
    while kept.len() < views && attempts < cfg.max_attempts {
        let batch = ((views - kept.len()) as u32).min(cfg.max_attempts - attempts);
        let candidates: Vec<(Matrix4<f64>, ViewBuffers)> = (0..batch)
            .map(|_| {
                let bufs = spare.pop().unwrap_or_else(|| plan.view_buffers());
                (cfg.bounds.sample(&mut rng), bufs)
            })
            .collect();
        attempts += batch;
        let rendered: Vec<_> = candidates
            .into_par_iter()
            .map(|(cam_k_from_cam, (mut rgb, mut mask))| {
                let valid = SCRATCH.with_borrow_mut(|scratch| {
                    splat_view(
                        &cloud,
                        &cam_k_from_cam,
                        &k_out,
                        ow,
                        oh,
                        scratch,
                        &mut rgb,
                        &mut mask,
                    )
                });
                (cam_k_from_cam, rgb, mask, coverage(valid, ow, oh))
            })
            .collect();
        for r in rendered {
            if f64::from(r.3) >= cfg.min_coverage && kept.len() < views {
                kept.push(r);
            } else {
                spare.push((r.1, r.2));
            }
        }
    }
    for (rgb, mask) in spare {
        plan.recycle(rgb);
        plan.recycle(mask);
    }
    if kept.len() < views {
        for (_, rgb, mask, _) in kept {
            plan.recycle(rgb);
            plan.recycle(mask);
        }
        return failed(REASON_COVERAGE);
    }
    let mut out = FrameViews {
        frame_index: frame.index,
        source_image: source_out.data,
        views: Vec::with_capacity(views),
        masks: Vec::with_capacity(views),
        coverage: Vec::with_capacity(views),
        cam_k_from_cam: Vec::with_capacity(views),
        cam_k_from_robot: Vec::with_capacity(views),
        cam_from_robot: frame.cam_from_robot,
        intrinsics: k_out,
    };
    for (cam_k_from_cam, rgb, mask, cov) in kept {
        out.views.push(rgb);
        out.masks.push(mask);
        out.coverage.push(cov);
        out.cam_k_from_robot
            .push(cam_k_from_cam * frame.cam_from_robot);
        out.cam_k_from_cam.push(cam_k_from_cam);
    }
    Ok(FrameOutcome::Written(Box::new(out)))
}

/// A view's RGB and mask buffers.
type ViewBuffers = (Vec<u8>, Vec<u8>);

/// A candidate view: `cam_k_from_cam`, RGB, mask, coverage.
type RenderedView = (Matrix4<f64>, Vec<u8>, Vec<u8>, f32);

/// Row-major entries of a 4×4 matrix.
fn row_major4(m: &Matrix4<f64>) -> impl Iterator<Item = f64> + '_ {
    (0..4).flat_map(move |i| (0..4).map(move |j| m[(i, j)]))
}

/// Stage 3: receives the rendered frames of every shard in `todo`, in manifest order, writes
/// each shard and hands it to the syncer. When a shard stores its views first (see
/// [`schema::shard_tensors`]), its header is written up front assuming every frame succeeds, and
/// each frame's views go to disk as soon as the frame arrives (only the masks, source images and
/// small tensors wait for the end of the shard). If a frame of the shard fails after all, the
/// views already on disk are read back and the shard is written again with the right header,
/// from memory. Both ways give the same bytes. Returns early (no error) when the render stage
/// stops sending; the shard in progress is then removed.
fn write_stage(
    plan: &Plan<'_>,
    todo: &[usize],
    rx: std::sync::mpsc::Receiver<FrameOutcome>,
    syncer: std::sync::mpsc::Sender<(PendingShard, ShardWritten)>,
) -> Result<()> {
    let ds = &plan.dataset;
    let fps = plan.config.frames_per_shard as usize;
    let k = plan.config.views as usize;
    let view_bytes = 3 * plan.out_w as usize * plan.out_h as usize;
    for &s in todo {
        let range = s * fps..((s + 1) * fps).min(ds.frames.len());
        let name = schema::shard_file_name(s);
        let all: Vec<&Frame> = ds.frames[range.clone()].iter().collect();
        let spec_dims = shard_dims(plan, all.len());
        let mut stream = if schema::views_first(&spec_dims) {
            let metadata = shard_metadata(plan, s, range.start, &all, &[]);
            Some(ShardStream::create(
                &plan.out(),
                &name,
                &metadata,
                &schema::shard_tensors(&spec_dims),
            )?)
        } else {
            None
        };
        let mut written: Vec<Box<FrameViews>> = Vec::with_capacity(all.len());
        let mut failures: Vec<FailedFrame> = Vec::new();
        for _ in 0..all.len() {
            let Ok(outcome) = rx.recv() else {
                return Ok(()); // dropping `stream` removes the partial shard
            };
            match outcome {
                FrameOutcome::Written(mut v) => {
                    if let (Some(st), true) = (stream.as_mut(), failures.is_empty()) {
                        for view in std::mem::take(&mut v.views) {
                            st.write(&view)?;
                            plan.recycle(view);
                        }
                    }
                    written.push(v);
                }
                FrameOutcome::Failed(f) => failures.push(f),
            }
        }
        let frames = written.len();
        let pending = match stream {
            Some(mut st) if failures.is_empty() => {
                for spec in schema::shard_tensors(&spec_dims)
                    .into_iter()
                    .filter(|t| t.name != tensor::VIEWS)
                {
                    for c in tensor_chunks(plan, spec.name, &mut written)? {
                        st.write(&c)?;
                        // (source images are not recycled: each frame makes a new one)
                        if let (Cow::Owned(b), tensor::MASKS) = (c, spec.name) {
                            plan.recycle(b);
                        }
                    }
                }
                st.finish()?
            }
            stream => {
                if let Some(mut st) = stream {
                    // The frames before the first failure had their views streamed; get them back.
                    for (j, v) in written.iter_mut().enumerate() {
                        if !v.views.is_empty() {
                            break;
                        }
                        for view in 0..k {
                            v.views.push(
                                st.read_back(((j * k + view) * view_bytes) as u64, view_bytes)?,
                            );
                        }
                    }
                }
                let frames_written: Vec<&Frame> =
                    written.iter().map(|v| &ds.frames[v.frame_index]).collect();
                let metadata = shard_metadata(plan, s, range.start, &frames_written, &failures);
                let mut tensors = Vec::new();
                for spec in schema::shard_tensors(&shard_dims(plan, frames)) {
                    let chunks = tensor_chunks(plan, spec.name, &mut written)?;
                    tensors.push(TensorData { spec, chunks });
                }
                write_shard_unsynced(&plan.out(), &name, &metadata, tensors)?
            }
        };
        let info = ShardWritten {
            file: name,
            sha256: pending.written.sha256.clone(),
            frames,
            views: (frames * k) as u64,
            bytes: pending.written.bytes,
            failures,
        };
        if syncer.send((pending, info)).is_err() {
            return Ok(()); // the syncer failed; its error is reported
        }
    }
    Ok(())
}

/// Shapes of a shard of `frames` frames.
fn shard_dims(plan: &Plan<'_>, frames: usize) -> ShardDims {
    ShardDims {
        frames,
        views: plan.config.views as usize,
        height: plan.out_h as usize,
        width: plan.out_w as usize,
        actions: plan.dataset.actions_shape,
        state: plan.dataset.state_len,
    }
}

/// The header metadata of shard `shard` holding `written` (in manifest order) and `failures`.
fn shard_metadata(
    plan: &Plan<'_>,
    shard: usize,
    first_frame_index: usize,
    written: &[&Frame],
    failures: &[FailedFrame],
) -> BTreeMap<String, String> {
    let ds = &plan.dataset;
    let json = |v: serde_json::Value| v.to_string();
    let mut metadata = BTreeMap::new();
    metadata.insert(meta::FORMAT.to_string(), schema::FORMAT.to_string());
    metadata.insert(meta::CONFIG.to_string(), plan.config.canonical_json());
    metadata.insert(meta::SHARD.to_string(), shard.to_string());
    metadata.insert(
        meta::FIRST_FRAME_INDEX.to_string(),
        first_frame_index.to_string(),
    );
    metadata.insert(
        meta::MANIFEST_FRAMES.to_string(),
        ds.frames.len().to_string(),
    );
    metadata.insert(
        meta::FRAME_IDS.to_string(),
        json(serde_json::json!(
            written.iter().map(|f| f.id.clone()).collect::<Vec<_>>()
        )),
    );
    metadata.insert(
        meta::FAILED.to_string(),
        json(serde_json::to_value(failures).unwrap_or_default()),
    );
    if ds.frames.iter().any(|f| f.episode.is_some()) {
        metadata.insert(
            meta::EPISODES.to_string(),
            json(serde_json::json!(
                written
                    .iter()
                    .map(|f| f.episode.clone())
                    .collect::<Vec<_>>()
            )),
        );
    }
    if ds.frames.iter().any(|f| f.instruction.is_some()) {
        metadata.insert(
            meta::INSTRUCTIONS.to_string(),
            json(serde_json::json!(
                written
                    .iter()
                    .map(|f| f.instruction.clone())
                    .collect::<Vec<_>>()
            )),
        );
    }
    metadata
}

/// The data of tensor `name` for the frames `written`, as chunks in order. The image buffers
/// (views, masks, source images) move out of `written`, so that each is freed once on disk.
fn tensor_chunks(
    plan: &Plan<'_>,
    name: &str,
    written: &mut [Box<FrameViews>],
) -> Result<Vec<Cow<'static, [u8]>>> {
    let ds = &plan.dataset;
    let frame_of = |v: &FrameViews| &ds.frames[v.frame_index];
    let owned = |v: Vec<u8>| Cow::Owned(v);
    Ok(match name {
        tensor::CAM_FROM_ROBOT => written
            .iter()
            .map(|v| owned(f64_bytes(row_major4(&v.cam_from_robot))))
            .collect(),
        tensor::CAM_K_FROM_CAM => written
            .iter()
            .map(|v| owned(f64_bytes(v.cam_k_from_cam.iter().flat_map(row_major4))))
            .collect(),
        tensor::CAM_K_FROM_ROBOT => written
            .iter()
            .map(|v| owned(f64_bytes(v.cam_k_from_robot.iter().flat_map(row_major4))))
            .collect(),
        tensor::INTRINSICS => written
            .iter()
            .map(|v| {
                let k = v.intrinsics.matrix();
                owned(f64_bytes(
                    (0..3).flat_map(|i| (0..3).map(move |j| k[(i, j)])),
                ))
            })
            .collect(),
        tensor::FRAME_INDEX => vec![owned(
            written
                .iter()
                .flat_map(|v| (v.frame_index as i64).to_le_bytes())
                .collect(),
        )],
        tensor::ACTIONS => written
            .iter()
            .map(|v| {
                owned(f32_bytes(
                    frame_of(v)
                        .actions
                        .as_ref()
                        .map(|a| a.data.clone())
                        .unwrap_or_default(),
                ))
            })
            .collect(),
        tensor::COVERAGE => written
            .iter()
            .map(|v| owned(f32_bytes(v.coverage.iter().copied())))
            .collect(),
        tensor::STATE => written
            .iter()
            .map(|v| owned(f32_bytes(frame_of(v).state.clone().unwrap_or_default())))
            .collect(),
        tensor::MASKS => written
            .iter_mut()
            .flat_map(|v| std::mem::take(&mut v.masks))
            .map(owned)
            .collect(),
        tensor::SOURCE_IMAGE => written
            .iter_mut()
            .map(|v| owned(std::mem::take(&mut v.source_image)))
            .collect(),
        tensor::VIEWS => written
            .iter_mut()
            .flat_map(|v| std::mem::take(&mut v.views))
            .map(owned)
            .collect(),
        other => {
            return Err(Error::bank(
                plan.out(),
                format!("no data for tensor {other}"),
            ));
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_threads_leave_a_core_to_the_writer_at_full_size() {
        let full = 640 * 480;
        assert_eq!(worker_threads(0, 2, full, full), 1);
        assert_eq!(worker_threads(0, 1, full, full), 1);
        assert_eq!(worker_threads(0, 16, full / 2, full), 15);
        assert_eq!(worker_threads(0, 2, 320 * 240, full), 2);
        assert_eq!(worker_threads(0, 16, 128 * 128, full), 16);
        assert_eq!(worker_threads(3, 16, full, full), 3);
    }

    #[test]
    fn partition_parsing() {
        assert_eq!(
            Partition::parse("1/3"),
            Ok(Partition { index: 1, count: 3 })
        );
        assert!(Partition::parse("3/3").is_err());
        assert!(Partition::parse("0/0").is_err());
        assert!(Partition::parse("x").is_err());
        let env = |pairs: &'static [(&'static str, &'static str)]| {
            move |k: &str| {
                pairs
                    .iter()
                    .find(|(a, _)| *a == k)
                    .map(|(_, v)| v.to_string())
            }
        };
        assert_eq!(
            Partition::from_slurm(env(&[
                ("SLURM_ARRAY_TASK_ID", "2"),
                ("SLURM_ARRAY_TASK_COUNT", "3")
            ])),
            Ok(Partition { index: 2, count: 3 })
        );
        assert_eq!(
            Partition::from_slurm(env(&[
                ("SLURM_ARRAY_TASK_ID", "5"),
                ("SLURM_ARRAY_TASK_MIN", "4"),
                ("SLURM_ARRAY_TASK_COUNT", "3")
            ])),
            Ok(Partition { index: 1, count: 3 })
        );
        assert!(Partition::from_slurm(env(&[])).is_err());
        // A resubmitted single task (--array=1) keeps its place with slurm/N.
        assert_eq!(
            Partition::from_slurm_with_count(
                "3",
                env(&[
                    ("SLURM_ARRAY_TASK_ID", "1"),
                    ("SLURM_ARRAY_TASK_MIN", "1"),
                    ("SLURM_ARRAY_TASK_COUNT", "1")
                ])
            ),
            Ok(Partition { index: 1, count: 3 })
        );
        assert!(
            Partition::from_slurm_with_count("3", env(&[("SLURM_ARRAY_TASK_ID", "3")])).is_err()
        );
    }
}
