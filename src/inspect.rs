//! `inspect`: a summary of a bank — frames, shards, views, size, coverage histogram, failures.

use crate::bank::index::read_coverage;
use crate::bank::{BankIndex, CoverageSummary, EpisodeViewsSummary, FailedFrame, ShardFile};
use crate::error::Result;
use serde::Serialize;
use std::fmt::Write as _;
use std::path::Path;

/// Number of coverage histogram bins over [0, 1].
pub const HISTOGRAM_BINS: usize = 10;

/// What `inspect` reports.
#[derive(Clone, Debug, Serialize)]
pub struct InspectReport {
    /// The format tag from `index.json`, `viewbank/1`.
    pub format: String,
    /// Version of the viewbank that wrote the index.
    pub tool_version: String,
    /// Frames in the manifest.
    pub manifest_frames: usize,
    /// Frames in the shards.
    pub frames_written: usize,
    /// Frames recorded as failed.
    pub frames_failed: usize,
    /// Number of shard files.
    pub shards: usize,
    /// Synthesized views per frame K.
    pub views_per_frame: u32,
    /// Synthesized views in the bank: `frames_written · views_per_frame`.
    pub views: usize,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Total size of the shard files, bytes.
    pub bytes: u64,
    /// Coverage (fraction of pixels in [0, 1]) over all views; `None` without views.
    pub coverage: Option<CoverageSummary>,
    /// Counts of views with coverage in `[i/10, (i+1)/10)` (the last bin includes 1.0).
    pub coverage_histogram: Vec<usize>,
    /// The failed frames with their reasons.
    pub failed: Vec<FailedFrame>,
    /// `--perturb-per episode`: the episodes' kept slots (absent for banks made per frame).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub episode_views: Option<EpisodeViewsSummary>,
    /// The bank's config (every setting that affects its bytes).
    pub config: crate::config::BankConfig,
}

/// Reads `index.json` and the shards' coverage.
pub fn inspect_bank(bank: &Path) -> Result<InspectReport> {
    let index = BankIndex::read(bank)?;
    let mut hist = vec![0usize; HISTOGRAM_BINS];
    for s in &index.shards {
        let path = bank.join(&s.file);
        for c in read_coverage(&ShardFile::open_header(&path)?)? {
            let bin = ((c * HISTOGRAM_BINS as f32) as usize).min(HISTOGRAM_BINS - 1);
            hist[bin] += 1;
        }
    }
    Ok(InspectReport {
        format: index.format.clone(),
        tool_version: index.tool_version.clone(),
        manifest_frames: index.manifest_frames,
        frames_written: index.frames_written,
        frames_failed: index.failed.len(),
        shards: index.shards.len(),
        views_per_frame: index.views,
        views: index.frames_written * index.views as usize,
        width: index.width,
        height: index.height,
        bytes: index.shards.iter().map(|s| s.bytes).sum(),
        coverage: index.coverage.clone(),
        coverage_histogram: hist,
        failed: index.failed.clone(),
        episode_views: index.episode_views.clone(),
        config: index.config,
    })
}

impl InspectReport {
    /// The lines of the settings that say how the views were made (renderer, hole filling,
    /// replaced views), each only when the config records it.
    fn write_view_settings(&self, s: &mut String) {
        if let Some(r) = &self.config.render {
            let _ = writeln!(s, "render        {}", r.describe());
        }
        if let Some(f) = &self.config.fill_holes {
            let _ = writeln!(
                s,
                "holes         filled ({}; the masks mark them 0)",
                f.name()
            );
        }
        if let Some(r) = &self.config.replaced_views {
            let _ = writeln!(
                s,
                "views         replaced by images rendered elsewhere (viewbank replace-views; blake3 {}); masks all 1",
                &r.blake3[..r.blake3.len().min(16)]
            );
        }
    }

    /// The human-readable text of `viewbank inspect`.
    pub fn to_text(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "format        {} (written by viewbank {})",
            self.format, self.tool_version
        );
        let _ = writeln!(
            s,
            "frames        {} written, {} failed, {} in the manifest",
            self.frames_written, self.frames_failed, self.manifest_frames
        );
        let _ = writeln!(
            s,
            "shards        {} ({:.1} MB)",
            self.shards,
            self.bytes as f64 / 1e6
        );
        let _ = writeln!(
            s,
            "views         {} ({} per frame, {}x{})",
            self.views, self.views_per_frame, self.width, self.height
        );
        let b = &self.config.bounds;
        let _ = writeln!(
            s,
            "perturbation  translation {}..{} m, rotation {}..{} deg, min coverage {}, seed {}",
            b.min_translation_m,
            b.max_translation_m,
            b.min_rotation_deg,
            b.max_rotation_deg,
            self.config.min_coverage,
            self.config.seed
        );
        self.write_view_settings(&mut s);
        if let Some(e) = &self.episode_views {
            let _ = writeln!(
                s,
                "per episode   one ΔT per view slot of an episode: {} episodes, {} of {} slots reach the min coverage on every frame",
                e.episodes, e.reached, e.slots
            );
            for b in &e.not_reached {
                let min = b
                    .min_coverage
                    .map_or("none (no geometry)".into(), |m| format!("{m:.4}"));
                let _ = writeln!(
                    s,
                    "  {} slot {}: kept attempt {}, min coverage {min}",
                    b.episode, b.slot, b.attempt
                );
            }
        }
        if let Some(c) = &self.coverage {
            let _ = writeln!(
                s,
                "coverage      mean {:.4}, min {:.4}, p5 {:.4}",
                c.mean, c.min, c.p5
            );
        }
        let max = self
            .coverage_histogram
            .iter()
            .copied()
            .max()
            .unwrap_or(0)
            .max(1);
        for (i, n) in self.coverage_histogram.iter().enumerate() {
            let bar = "#".repeat((40 * n).div_ceil(max).min(40) * usize::from(*n > 0));
            let line = format!(
                "  {:.1}-{:.1}  {n:>8}  {bar}",
                i as f64 / 10.0,
                (i + 1) as f64 / 10.0
            );
            let _ = writeln!(s, "{}", line.trim_end());
        }
        if self.failed.is_empty() {
            let _ = writeln!(s, "failures      none");
        } else {
            let _ = writeln!(s, "failures      {}", self.failed.len());
            for f in &self.failed {
                let _ = writeln!(s, "  {} (frame {}): {}", f.id, f.frame_index, f.reason);
            }
        }
        s
    }
}
