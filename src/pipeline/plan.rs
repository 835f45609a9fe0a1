//! The checked plan of a run: the dataset, the bank config, the output size, which frames each
//! shard holds ([`ShardLayout`], the one range formula) and how many threads, frames in flight
//! and recycled buffers the run uses ([`Budget`]).

use super::inputs::InputDigests;
use super::options::CheckedOptions;
use super::pool::Buffers;
use super::spans::{self as episodes, Choices, SlotView};
use crate::bank::shard::MAX_HEADER_BYTES;
use crate::config::BankConfig;
use crate::error::{Error, Result};
use crate::geometry::GeometrySource;
use crate::input::{Dataset, EpisodeSpan, Frame};
use crate::perturb::PerturbPer;
pub use crate::schema::ShardLayout;
use crate::schema::{self, ShardDims};
use std::collections::HashSet;
use std::path::Path;

/// Threads, queue bounds and pool sizes of a run. Memory is bounded by these, not by the
/// dataset (docs/SCALING.md has the resulting memory model).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Budget {
    /// Render worker threads (see [`worker_threads`]).
    pub workers: usize,
    /// Frames decoded per call of the geometry source: its batch size, at least two per
    /// worker so that depth-file reads keep every worker fed.
    pub geometry_chunk: usize,
    /// Decoded frames with their geometry queued for rendering (two chunks: one being
    /// rendered while the next is prepared).
    pub prepared_queue: usize,
    /// Frames rendered at once: enough to keep every worker busy (a frame's candidate views
    /// also run in parallel), at least 2, never more than two shards' worth.
    pub render_window: usize,
    /// Rendered frames queued for the writer (one: the writer keeps up or rendering waits).
    pub writer_queue: usize,
    /// Finished shards waiting for the syncer (each holds an open file until it is synced and
    /// renamed): a small fixed number, so a slow disk makes the writer wait instead of the run
    /// running out of file descriptors.
    pub sync_queue: usize,
    /// View buffers kept for reuse: every frame that can be in flight at once (render
    /// window + writer queue + the writer's own frame, plus [`FRAME_HEADROOM`]) times the
    /// buffers one frame holds (its K views and up to two rejected candidates).
    pub rgb_buffers: usize,
    /// Mask buffers kept for reuse: as many as view buffers, plus a shard's masks, which wait
    /// in the writer until the end of the shard.
    pub mask_buffers: usize,
    /// Point clouds kept for reuse (one per frame being rendered; a generous bound).
    pub clouds: usize,
}

/// Finished shards that may wait for the syncer at once (see [`Budget::sync_queue`]).
pub const SHARDS_AWAITING_SYNC: usize = 2;

/// Frames beyond the render window, writer queue and writer whose buffers the pools keep:
/// buffers on their way back from the writer and frames the geometry stage has decoded ahead.
/// Measured (docs/PERFORMANCE.md): with it, a run allocates no view buffer after warm-up.
pub const FRAME_HEADROOM: usize = 5;

impl Budget {
    /// A rayon pool of the run's [`Budget::workers`] threads.
    pub fn worker_pool(&self) -> Result<rayon::ThreadPool> {
        rayon::ThreadPoolBuilder::new()
            .num_threads(self.workers)
            .build()
            .map_err(|e| Error::Config(format!("cannot start {} threads ({e})", self.workers)))
    }

    /// The budget for `requested` worker threads (0 = from the cores), a geometry source
    /// preferring batches of `geometry_batch`, K = `views`, F = `frames_per_shard`, and output
    /// and largest source images of `out_pixels` and `source_pixels`.
    pub fn new(
        requested: usize,
        geometry_batch: usize,
        views: usize,
        frames_per_shard: usize,
        out_pixels: u64,
        source_pixels: u64,
    ) -> Budget {
        let workers = worker_threads(requested, available_cores(), out_pixels, source_pixels);
        let geometry_chunk = geometry_batch.max(2 * workers).max(1);
        let render_window = (workers + 1).min(2 * frames_per_shard).max(2);
        let writer_queue = 1;
        let writer_frame = 1;
        let frames_in_flight = workers + 1 + writer_queue + writer_frame + FRAME_HEADROOM;
        let rgb_buffers = frames_in_flight * (views + 2);
        Budget {
            workers,
            geometry_chunk,
            prepared_queue: 2 * geometry_chunk,
            render_window,
            writer_queue,
            sync_queue: SHARDS_AWAITING_SYNC,
            rgb_buffers,
            mask_buffers: rgb_buffers + frames_per_shard * views,
            clouds: 64,
        }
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

/// Everything a run needs to know before it starts, built once from the checked options.
pub(crate) struct Plan<'a> {
    /// The run's settings.
    pub opts: &'a CheckedOptions,
    /// Where shards are written: the bank, or its staging directory (`bank::staging`) when
    /// `--overwrite` replaces a bank.
    pub write_dir: std::path::PathBuf,
    /// Whether `write_dir` is the staging directory (swapped in when complete).
    pub staging: bool,
    /// The loaded dataset (manifest and cameras).
    pub dataset: Dataset,
    /// The bank config (stored in every shard).
    pub config: BankConfig,
    /// Output image width, pixels.
    pub out_w: u32,
    /// Output image height, pixels.
    pub out_h: u32,
    /// Which frames each shard holds.
    pub layout: ShardLayout,
    /// Threads, queues and pools.
    pub budget: Budget,
    /// Recycled buffers.
    pub buffers: Buffers,
    /// Digests of the input files (shared files hashed once).
    pub inputs: InputDigests,
    /// How the shard header's size limit is shared among frames.
    pub header: HeaderBudget,
    /// `--perturb-per episode`: the episodes of the loaded frames, in order (the window is
    /// widened to whole episodes, see `episodes.rs`); empty per frame.
    pub episodes: Vec<EpisodeSpan>,
    /// `--perturb-per episode`: the ΔT kept per slot of each episode a shard to do holds,
    /// set by `episodes::choose` after resume; empty per frame.
    pub choices: Choices,
}

/// The shard header's size limit ([`MAX_HEADER_BYTES`], the same constant the reader
/// enforces), shared among frames: after a fixed part (the config, the tensor table, the
/// keys), each frame of a shard may use `per_frame` bytes for its id, episode and
/// instruction as they appear in the header. A frame that needs more is recorded as failed
/// (`metadata too large`), so no shard is ever written that its reader would refuse. The
/// share depends only on the config, so a frame's fate does not depend on its neighbours.
#[derive(Debug)]
pub struct HeaderBudget {
    /// Header bytes each frame may use.
    pub per_frame: usize,
    /// Manifest indices of the loaded frames that need more.
    pub oversize: HashSet<usize>,
}

/// Header bytes kept for everything but the frames' own metadata, besides the config.
const HEADER_FIXED_BYTES: usize = 64 * 1024;

/// Header bytes of an `episode_views` record besides its name and slots (keys, braces), as
/// escaped in the header; generous.
const EPISODE_RECORD_BYTES: usize = 48;
/// Header bytes of one slot entry, `{\"attempt\":4294967295,\"min_coverage\":...,\"reached\":false}`
/// escaped: at most ~90; generous.
const SLOT_RECORD_BYTES: usize = 112;

/// Bytes a string takes in the header: JSON-escaped as an element of a metadata array, and
/// that array escaped again as the metadata's string value; plus a separator.
fn header_bytes_of(s: &str) -> usize {
    let once = serde_json::Value::String(s.to_string()).to_string();
    serde_json::Value::String(once).to_string().len() - 2 + 1
}

impl HeaderBudget {
    /// Shares the header limit of a bank with `config` among `frames_per_shard` frames; a
    /// frame that could not even be recorded as failed (its id alone is too long) is an error.
    ///
    /// With `--perturb-per episode` each frame's share also pays for its episode's
    /// `episode_views` record (the name and `views` slot entries), as if every frame were an
    /// episode of its own: a bound that depends only on the frame and the config.
    pub fn new(
        config: &BankConfig,
        frames_per_shard: usize,
        frames: &[Frame],
    ) -> Result<HeaderBudget> {
        let per_episode = config.perturb_per == PerturbPer::Episode;
        let fixed = header_bytes_of(&config.canonical_json()) + HEADER_FIXED_BYTES;
        let limit = MAX_HEADER_BYTES as usize;
        let per_frame = limit.saturating_sub(fixed) / frames_per_shard.max(1);
        let mut oversize = HashSet::new();
        for f in frames {
            let id = header_bytes_of(&f.id);
            // Recorded as failed: {"id":…,"frame_index":N,"reason":"metadata too large"}
            let as_failed = id + 96;
            if as_failed > per_frame {
                return Err(Error::Frame {
                    frame_id: f.id.chars().take(64).collect(),
                    msg: format!(
                        "its id is {} bytes; with --frames-per-shard {frames_per_shard} each frame has {per_frame} bytes of the {limit}-byte shard header (use fewer frames per shard or shorter ids)",
                        f.id.len()
                    ),
                    path: f.image.clone(),
                });
            }
            let episode = f.episode.as_deref().map_or(5, header_bytes_of);
            let record = match per_episode {
                true => episode + EPISODE_RECORD_BYTES + config.views as usize * SLOT_RECORD_BYTES,
                false => 0,
            };
            let written =
                id + episode + f.instruction.as_deref().map_or(5, header_bytes_of) + record;
            if written > per_frame {
                oversize.insert(f.index);
            }
        }
        Ok(HeaderBudget {
            per_frame,
            oversize,
        })
    }
}

impl<'a> Plan<'a> {
    /// Loads the dataset and settles the output size, the config, the layout and the budget.
    pub fn new(opts: &'a CheckedOptions, geometry: &dyn GeometrySource) -> Result<Plan<'a>> {
        let (dataset, episodes) = load_window_with_episodes(opts)?;
        let (out_w, out_h) = output_size(&dataset, opts.resize)?;
        let config = BankConfig {
            format: schema::FORMAT.to_string(),
            dataset_blake3: dataset.digest.clone(),
            views: opts.views,
            min_coverage: opts.min_coverage,
            max_attempts: opts.max_attempts,
            perturb_per: opts.perturb_per,
            bounds: opts.bounds,
            seed: opts.seed,
            frames_per_shard: opts.frames_per_shard,
            resize: opts.resize.map(|(w, h)| [w, h]),
            geometry: geometry.describe(),
            render: opts.render.for_config(),
            fill_holes: opts.fill_holes,
            replaced_views: None,
            source: dataset.source.clone(),
        };
        let source_pixels = dataset
            .frames
            .iter()
            .map(|f| u64::from(f.width) * u64::from(f.height))
            .max()
            .unwrap_or(0);
        let frames_per_shard = opts.frames_per_shard as usize;
        let header = HeaderBudget::new(&config, frames_per_shard, &dataset.frames)?;
        let budget = Budget::new(
            opts.threads,
            geometry.batch_size(),
            opts.views as usize,
            frames_per_shard,
            u64::from(out_w) * u64::from(out_h),
            source_pixels,
        );
        preflight_memory(
            &budget,
            opts.views as usize,
            (out_w, out_h),
            source_pixels,
            frames_per_shard.min(dataset.frames.len()).max(1),
            record_extra_bytes(&dataset),
        )?;
        let write_dir = crate::bank::staging::write_dir(&opts.out, &config, opts.overwrite)?;
        Ok(Plan {
            opts,
            staging: write_dir != opts.out,
            write_dir,
            layout: ShardLayout::new(frames_per_shard, dataset.total_frames),
            dataset,
            config,
            out_w,
            out_h,
            buffers: Buffers::new(out_w, out_h, &budget, opts.render),
            budget,
            inputs: InputDigests::default(),
            header,
            episodes,
            choices: Choices::new(),
        })
    }

    /// The directory shards are written to (the bank, or its staging directory).
    pub fn out(&self) -> &Path {
        &self.write_dir
    }

    /// The manifest frames of shard `s`.
    pub fn shard_frames(&self, s: usize) -> &[Frame] {
        let r = self.layout.frames(s);
        let first = self.dataset.first_frame;
        &self.dataset.frames[r.start - first..r.end - first]
    }

    /// The frame with manifest index `index` (in the loaded window).
    pub fn frame(&self, index: usize) -> &Frame {
        &self.dataset.frames[index - self.dataset.first_frame]
    }

    /// The loaded frames at manifest positions `range`.
    pub fn frames_at(&self, range: std::ops::Range<usize>) -> &[Frame] {
        let first = self.dataset.first_frame;
        &self.dataset.frames[range.start - first..range.end - first]
    }

    /// The digest of shard `s`'s inputs as they are now (see `inputs.rs`). With
    /// `--perturb-per episode` a shard's views depend on every frame of its episodes, so it
    /// covers those frames.
    pub fn shard_inputs(&self, s: usize) -> Result<String> {
        if self.config.perturb_per == PerturbPer::Frame {
            return self.inputs.shard(&self.dataset.root, self.shard_frames(s));
        }
        let episodes: Vec<(&str, &[Frame])> =
            episodes::episodes_in(&self.episodes, &self.layout.frames(s))
                .iter()
                .map(|e| (e.episode.as_str(), self.frames_at(e.frames.clone())))
                .collect();
        self.inputs.shard_of_episodes(&self.dataset.root, &episodes)
    }

    /// `--perturb-per episode`: the kept ΔT of each slot of `frame`'s episode (`None` per
    /// frame). A frame whose episode was not chosen is a bug.
    pub fn episode_views(&self, frame: &Frame) -> Result<Option<&[SlotView]>> {
        if self.config.perturb_per == PerturbPer::Frame {
            return Ok(None);
        }
        frame
            .episode
            .as_deref()
            .and_then(|e| self.choices.get(e))
            .map(|v| Some(&v[..]))
            .ok_or_else(|| {
                Error::Internal(format!("frame {}: no ΔT chosen for its episode", frame.id))
            })
    }

    /// Tensor shapes of a shard of `frames` frames.
    pub fn shard_dims(&self, frames: usize) -> ShardDims {
        ShardDims {
            frames,
            views: self.config.views as usize,
            height: self.out_h as usize,
            width: self.out_w as usize,
            actions: self.dataset.actions_shape,
            state: self.dataset.state_len,
            action_valid: self.dataset.actions_shape.is_some(),
            lerobot: self.dataset.frames.iter().any(|f| f.lerobot.is_some()),
        }
    }
}

/// Bytes a frame's record holds besides its images: its action chunk (float32 values and
/// validity flags) and state, each held twice while the writer encodes them.
fn record_extra_bytes(dataset: &Dataset) -> u64 {
    let actions = dataset
        .actions_shape
        .map_or(0, |(t, d)| (t as u64).saturating_mul(4 * d as u64 + 1));
    let state = dataset.state_len.map_or(0, |s| 4 * s as u64);
    actions.saturating_add(state).saturating_mul(2)
}

/// Reserves, and frees at once, what the first shard needs at the least — its first frame's
/// views and two rejected candidates (RGB + mask), point cloud (positions and colours), source
/// image and each worker's z-buffer; the masks and source images of the shard's `shard_frames`
/// frames, which wait in the writer until the shard ends; and those frames' actions and state
/// (`extra_per_frame`) — so that settings that cannot fit (`--resize 16384x16384`, `--views
/// 100000`, `--chunk 10000000` under `ulimit -v`) fail before any work, and before any file
/// is created, with [`Error::OutOfMemory`], not an abort. Under a cgroup limit (no
/// address-space limit) the kernel grants the reservation and may kill the process later
/// instead; docs/SCALING.md has the memory model to size a job by.
fn preflight_memory(
    budget: &Budget,
    views: usize,
    (out_w, out_h): (u32, u32),
    source_pixels: u64,
    shard_frames: usize,
    extra_per_frame: u64,
) -> Result<()> {
    let out_pix = u64::from(out_w) * u64::from(out_h);
    let k = views as u64;
    let f = shard_frames as u64;
    let bytes = ((k + 2).saturating_mul(4).saturating_mul(out_pix))
        .saturating_add(15u64.saturating_mul(source_pixels.max(out_pix)))
        .saturating_add(3 * source_pixels)
        .saturating_add(8 * out_pix * budget.workers as u64)
        .saturating_add(f.saturating_mul(k + 3).saturating_mul(out_pix))
        .saturating_add(f.saturating_add(1).saturating_mul(extra_per_frame));
    let len = usize::try_from(bytes).unwrap_or(usize::MAX);
    let mut probe: Vec<u8> = Vec::new();
    probe.try_reserve_exact(len).map_err(|_| Error::OutOfMemory {
        what: format!(
            "a shard's working set ({views} views of {out_w}x{out_h} per frame plus two candidates, the masks and source images of its {shard_frames} frames{}, a point cloud and {} z-buffers; fewer --views, a smaller --resize or fewer --frames-per-shard need less)",
            if extra_per_frame > 0 {
                " with their actions and state"
            } else {
                ""
            },
            budget.workers
        ),
        bytes,
    })?;
    Ok(())
}

/// Loads the frames this partition's shards hold, from whatever format the dataset is in (a
/// LeRobot dataset reads only those rows, viewbank's directory format parses only those
/// manifest lines). With `--perturb-per episode` the window is widened to whole episodes (an
/// episode's choice needs all its frames).
pub fn load_window(opts: &CheckedOptions) -> Result<Dataset> {
    load_window_with_episodes(opts).map(|(dataset, _)| dataset)
}

/// [`load_window`], with the spans of the loaded episodes (`--perturb-per episode`; none
/// per frame).
fn load_window_with_episodes(opts: &CheckedOptions) -> Result<(Dataset, Vec<EpisodeSpan>)> {
    let input = crate::input::open_input(&opts.dataset, &opts.input_options())?;
    let layout = ShardLayout::new(opts.frames_per_shard as usize, input.total_frames());
    let shards = opts.partition.shards(layout.shards());
    let window = if shards.is_empty() {
        0..0
    } else {
        layout.frames(shards.start).start..layout.frames(shards.end - 1).end
    };
    if opts.perturb_per == PerturbPer::Frame {
        return Ok((input.load(window)?, Vec::new()));
    }
    let (window, spans) = episodes::widen(input.episode_spans()?, window);
    let dataset = input.load(window)?;
    episodes::check_loaded(&dataset, &spans)?;
    Ok((dataset, spans))
}

/// The bank's image size: `--resize`, or the one size all frames share.
fn output_size(dataset: &Dataset, resize: Option<(u32, u32)>) -> Result<(u32, u32)> {
    if let Some(r) = resize {
        return Ok(r);
    }
    // A partition task with no shards loads no frames and writes nothing.
    let Some(first) = dataset.frames.first() else {
        return Ok((1, 1));
    };
    if let Some(f) = dataset
        .frames
        .iter()
        .find(|f| (f.width, f.height) != (first.width, first.height))
    {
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
            path: dataset.manifest_path.clone(),
        });
    }
    Ok((first.width, first.height))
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
    fn shard_ranges_tile_the_manifest() {
        for (fps, n) in [(1, 5), (4, 10), (16, 16), (3, 0), (7, 6)] {
            let l = ShardLayout::new(fps, n);
            let mut next = 0;
            for s in 0..l.shards() {
                let r = l.frames(s);
                assert_eq!(r.start, next);
                assert!(!r.is_empty() && r.len() <= fps);
                next = r.end;
            }
            assert_eq!(next, n);
            assert!(l.frames(l.shards()).is_empty());
        }
    }

    #[test]
    fn budget_matches_the_measured_sizes() {
        // Two workers, K = 10, F = 16: (2 + 8) frames × 12 buffers, and a shard's masks more.
        let b = Budget::new(2, 1, 10, 16, 100, 100);
        assert_eq!(b.rgb_buffers, 10 * 12);
        assert_eq!(b.mask_buffers, 10 * 12 + 16 * 10);
        assert_eq!(b.render_window, 3);
        assert_eq!(b.geometry_chunk, 4);
        assert_eq!(Budget::new(8, 1, 10, 1, 100, 100).render_window, 2);
    }
}
