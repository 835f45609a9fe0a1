//! `generate`: the pipeline from a dataset to a bank.
//!
//! Shards are made in order; within a shard, frames run in parallel on the rayon pool (and a
//! frame's candidate views in parallel too), while a writer thread writes the previous shard.
//! At most two shards are in memory. Output bytes depend only on the input and the
//! [`BankConfig`], never on thread count, partitioning or scheduling: a frame's randomness is
//! [`crate::perturb::frame_rng`]`(seed, id)`, and view selection takes, in draw order, the first
//! `views` candidates whose coverage reaches the minimum.

use crate::bank::index::{FailedFrame, build_index_with_hashes, shards_present};
use crate::bank::shard::{TensorData, f32_bytes, f64_bytes};
use crate::bank::{BankIndex, read_shard_header, write_shard};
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
    /// Worker threads (0 = all cores).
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
}

/// A frame's finished views.
struct FrameViews {
    frame_index: usize,
    id: String,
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

/// Everything one shard needs, once computed.
struct ShardJob {
    shard: usize,
    first_frame_index: usize,
    outcomes: Vec<FrameOutcome>,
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
    let plan = Plan {
        opts,
        dataset,
        config,
        out_w,
        out_h,
    };
    let fps = opts.frames_per_shard as usize;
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
        .num_threads(opts.threads)
        .build()
        .map_err(|e| Error::Config(format!("cannot start {} threads ({e})", opts.threads)))?;

    let (tx, rx) = std::sync::mpsc::sync_channel::<ShardJob>(0);
    let geometry_ns = std::sync::atomic::AtomicU64::new(0);
    let geometry_ns_ref = &geometry_ns;
    let written = std::thread::scope(|scope| -> Result<Vec<ShardWritten>> {
        let plan_ref = &plan;
        let writer = scope.spawn(move || -> Result<Vec<ShardWritten>> {
            let mut done = Vec::new();
            for job in rx {
                let frames = job
                    .outcomes
                    .iter()
                    .filter(|o| matches!(o, FrameOutcome::Written(_)))
                    .count();
                let views = (frames * plan_ref.config.views as usize) as u64;
                let shard = job.shard;
                let (written, failures) = write_shard_job(plan_ref, job)?;
                let bytes = written.bytes;
                progress.shard_done(&schema::shard_file_name(shard), frames, false);
                done.push(ShardWritten {
                    file: schema::shard_file_name(shard),
                    sha256: written.sha256,
                    frames,
                    views,
                    bytes,
                    failures,
                });
            }
            Ok(done)
        });
        // Stage 1 (own thread): decode frames in parallel and get their geometry, in manifest
        // order, in chunks of the geometry source's batch size. A model runs here, overlapping
        // the rendering of earlier frames. The bounded channel keeps memory bounded.
        let chunk = geometry
            .batch_size()
            .max(2 * pool.current_num_threads())
            .max(1);
        let (ptx, prx) = std::sync::mpsc::sync_channel::<Result<Prepared>>(2 * chunk);
        let todo_frames: Vec<&Frame> = todo
            .iter()
            .flat_map(|&s| &plan.dataset.frames[s * fps..((s + 1) * fps).min(n_frames)])
            .collect();
        let pool_ref = &pool;
        let out_size = (plan.out_w, plan.out_h);
        scope.spawn(move || {
            for frames in todo_frames.chunks(chunk) {
                let decoded: Vec<Result<Rgb8>> =
                    pool_ref.install(|| frames.par_iter().map(|f| decode_frame(f)).collect());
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
        // Stage 2 (this thread, parallel on the pool): render each shard's frames; stage 3
        // (the writer thread) writes the previous shard meanwhile.
        let compute = || -> Result<()> {
            for &s in &todo {
                let range = s * fps..((s + 1) * fps).min(n_frames);
                let frames = &plan.dataset.frames[range.clone()];
                // Each frame is rendered on the pool as soon as its geometry arrives, so the
                // model (stage 1) and rendering overlap frame by frame, not shard by shard.
                let mut slots: Vec<Option<Result<FrameOutcome>>> =
                    (0..frames.len()).map(|_| None).collect();
                let mut stage1_error = None;
                let plan_ref = &plan;
                pool.in_place_scope(|sc| {
                    for (f, slot) in frames.iter().zip(slots.iter_mut()) {
                        let p = match prx.recv() {
                            Ok(Ok(p)) => p,
                            Ok(Err(e)) => {
                                stage1_error = Some(e);
                                break;
                            }
                            Err(_) => {
                                stage1_error = Some(Error::Internal(
                                    "the geometry stage stopped early".into(),
                                ));
                                break;
                            }
                        };
                        sc.spawn(move |_| {
                            let r = render_frame(plan_ref, f, p);
                            match &r {
                                Ok(FrameOutcome::Written(_)) => {
                                    progress.frame_done(u64::from(opts.views), false)
                                }
                                Ok(FrameOutcome::Failed(ff)) => {
                                    progress.frame_done(0, true);
                                    progress
                                        .note(&format!("frame {} failed: {}", ff.id, ff.reason));
                                }
                                Err(_) => {}
                            }
                            *slot = Some(r);
                        });
                    }
                });
                if let Some(e) = stage1_error {
                    return Err(e);
                }
                let outcomes: Vec<Result<FrameOutcome>> = slots
                    .into_iter()
                    .map(|s| {
                        s.unwrap_or_else(|| Err(Error::Internal("a frame was not rendered".into())))
                    })
                    .collect();
                let mut ok = Vec::with_capacity(outcomes.len());
                for o in outcomes {
                    let o = o?;
                    if let (true, FrameOutcome::Failed(ff)) = (opts.fail_fast, &o) {
                        return Err(Error::FrameFailed {
                            frame_id: ff.id.clone(),
                            reason: ff.reason.clone(),
                        });
                    }
                    ok.push(o);
                }
                if tx
                    .send(ShardJob {
                        shard: s,
                        first_frame_index: range.start,
                        outcomes: ok,
                    })
                    .is_err()
                {
                    break; // the writer failed; its error is reported below
                }
            }
            Ok(())
        };
        let computed = compute();
        drop(tx);
        drop(prx);
        let done = writer
            .join()
            .map_err(|_| Error::Internal("the writer thread panicked".into()))?;
        computed?;
        done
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
    })
}

impl Plan<'_> {
    fn out(&self) -> PathBuf {
        self.opts.out.clone()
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
    let source_out: Rgb8 = resize_rgb(&image, ow, oh);
    let cloud = if (depth.width, depth.height) == (frame.width, frame.height) {
        PointCloud::from_depth(
            &depth.depth_m,
            &image.data,
            frame.width,
            frame.height,
            &frame.k,
        )
    } else if (depth.width, depth.height) == (ow, oh) {
        PointCloud::from_depth(&depth.depth_m, &source_out.data, ow, oh, &k_out)
    } else {
        return Err(Error::Geometry {
            frame_id: frame.id.clone(),
            msg: format!(
                "depth is {}x{}, expected {}x{} or {ow}x{oh}",
                depth.width, depth.height, frame.width, frame.height
            ),
        });
    };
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
    let n_pix = ow as usize * oh as usize;
    let mut rng = frame_rng(cfg.seed, &frame.id);
    let mut kept: Vec<RenderedView> = Vec::with_capacity(views);
    // Buffers of rejected candidates are reused by the next ones (the splat writes every byte).
    let mut spare: Vec<ViewBuffers> = Vec::new();
    let mut attempts = 0u32;
    while kept.len() < views && attempts < cfg.max_attempts {
        let batch = ((views - kept.len()) as u32).min(cfg.max_attempts - attempts);
        let candidates: Vec<(Matrix4<f64>, ViewBuffers)> = (0..batch)
            .map(|_| {
                let bufs = spare
                    .pop()
                    .unwrap_or_else(|| (vec![0u8; 3 * n_pix], vec![0u8; n_pix]));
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
    if kept.len() < views {
        return failed(REASON_COVERAGE);
    }
    let mut out = FrameViews {
        frame_index: frame.index,
        id: frame.id.clone(),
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

/// Writes one shard; returns its size and its failures.
fn write_shard_job(
    plan: &Plan<'_>,
    job: ShardJob,
) -> Result<(crate::bank::shard::Written, Vec<FailedFrame>)> {
    let ds = &plan.dataset;
    let mut written: Vec<Box<FrameViews>> = Vec::with_capacity(job.outcomes.len());
    let mut failures: Vec<FailedFrame> = Vec::new();
    for o in job.outcomes {
        match o {
            FrameOutcome::Written(v) => written.push(v),
            FrameOutcome::Failed(f) => failures.push(f),
        }
    }
    // The image buffers move into the writer, which frees each as soon as it is on disk.
    let mut masks_all: Vec<Vec<u8>> = Vec::new();
    let mut sources_all: Vec<Vec<u8>> = Vec::new();
    let mut views_all: Vec<Vec<u8>> = Vec::new();
    for v in &mut written {
        masks_all.append(&mut v.masks);
        sources_all.push(std::mem::take(&mut v.source_image));
        views_all.append(&mut v.views);
    }
    let written: Vec<&FrameViews> = written.iter().map(|v| v.as_ref()).collect();
    let dims = ShardDims {
        frames: written.len(),
        views: plan.config.views as usize,
        height: plan.out_h as usize,
        width: plan.out_w as usize,
        actions: ds.actions_shape,
        state: ds.state_len,
    };
    let frame_of = |v: &FrameViews| &ds.frames[v.frame_index];
    let mut tensors = Vec::new();
    for spec in schema::shard_tensors(&dims) {
        let chunks: Vec<Cow<'_, [u8]>> = match spec.name {
            tensor::CAM_FROM_ROBOT => written
                .iter()
                .map(|v| Cow::Owned(f64_bytes(row_major4(&v.cam_from_robot))))
                .collect(),
            tensor::CAM_K_FROM_CAM => written
                .iter()
                .map(|v| Cow::Owned(f64_bytes(v.cam_k_from_cam.iter().flat_map(row_major4))))
                .collect(),
            tensor::CAM_K_FROM_ROBOT => written
                .iter()
                .map(|v| Cow::Owned(f64_bytes(v.cam_k_from_robot.iter().flat_map(row_major4))))
                .collect(),
            tensor::INTRINSICS => written
                .iter()
                .map(|v| {
                    let k = v.intrinsics.matrix();
                    Cow::Owned(f64_bytes(
                        (0..3).flat_map(|i| (0..3).map(move |j| k[(i, j)])),
                    ))
                })
                .collect(),
            tensor::FRAME_INDEX => vec![Cow::Owned(
                written
                    .iter()
                    .flat_map(|v| (v.frame_index as i64).to_le_bytes())
                    .collect(),
            )],
            tensor::ACTIONS => written
                .iter()
                .map(|v| {
                    Cow::Owned(f32_bytes(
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
                .map(|v| Cow::Owned(f32_bytes(v.coverage.iter().copied())))
                .collect(),
            tensor::STATE => written
                .iter()
                .map(|v| Cow::Owned(f32_bytes(frame_of(v).state.clone().unwrap_or_default())))
                .collect(),
            tensor::MASKS => std::mem::take(&mut masks_all)
                .into_iter()
                .map(Cow::Owned)
                .collect(),
            tensor::SOURCE_IMAGE => std::mem::take(&mut sources_all)
                .into_iter()
                .map(Cow::Owned)
                .collect(),
            tensor::VIEWS => std::mem::take(&mut views_all)
                .into_iter()
                .map(Cow::Owned)
                .collect(),
            other => {
                return Err(Error::bank(
                    plan.out(),
                    format!("no data for tensor {other}"),
                ));
            }
        };
        tensors.push(TensorData { spec, chunks });
    }
    let json = |v: serde_json::Value| v.to_string();
    let mut metadata = BTreeMap::new();
    metadata.insert(meta::FORMAT.to_string(), schema::FORMAT.to_string());
    metadata.insert(meta::CONFIG.to_string(), plan.config.canonical_json());
    metadata.insert(meta::SHARD.to_string(), job.shard.to_string());
    metadata.insert(
        meta::FIRST_FRAME_INDEX.to_string(),
        job.first_frame_index.to_string(),
    );
    metadata.insert(
        meta::MANIFEST_FRAMES.to_string(),
        ds.frames.len().to_string(),
    );
    metadata.insert(
        meta::FRAME_IDS.to_string(),
        json(serde_json::json!(
            written.iter().map(|v| v.id.clone()).collect::<Vec<_>>()
        )),
    );
    metadata.insert(
        meta::FAILED.to_string(),
        json(serde_json::to_value(&failures).unwrap_or_default()),
    );
    if ds.frames.iter().any(|f| f.episode.is_some()) {
        metadata.insert(
            meta::EPISODES.to_string(),
            json(serde_json::json!(
                written
                    .iter()
                    .map(|v| frame_of(v).episode.clone())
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
                    .map(|v| frame_of(v).instruction.clone())
                    .collect::<Vec<_>>()
            )),
        );
    }
    let w = write_shard(
        &plan.out(),
        &schema::shard_file_name(job.shard),
        &metadata,
        tensors,
    )?;
    Ok((w, failures))
}

#[cfg(test)]
mod tests {
    use super::*;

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
