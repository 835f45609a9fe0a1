//! The bank's config: every setting that affects the bytes of a bank, as canonical JSON (keys
//! sorted, no whitespace). It is stored in every shard and in `index.json`; resume and
//! `--overwrite` decisions compare it. Thread count and partitioning are not in it: they never
//! change the bytes.

use crate::perturb::{PerturbPer, PerturbationBounds};
use serde::{Deserialize, Serialize};

/// Settings that determine a bank's content.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BankConfig {
    /// The format tag, `viewbank/1`.
    pub format: String,
    /// BLAKE3 of `cameras.json` followed by `frames.jsonl` (a LeRobot dataset: of its
    /// metadata and calibration, docs/FORMAT.md), hex.
    pub dataset_blake3: String,
    /// Synthesized views kept per frame (`--views`).
    pub views: u32,
    /// Smallest coverage a kept view must reach, a fraction in [0, 1] (`--min-coverage`).
    pub min_coverage: f64,
    /// Candidate perturbations drawn per frame before it fails (`--max-attempts`).
    pub max_attempts: u32,
    /// What one sampled ΔT is shared by (`--perturb-per`): absent for `frame`, so banks keep
    /// the bytes they had before the flag; `"episode"` otherwise.
    #[serde(default, skip_serializing_if = "PerturbPer::is_frame")]
    pub perturb_per: PerturbPer,
    /// Perturbation bounds (metres, degrees); serialized as four flat keys.
    #[serde(flatten)]
    pub bounds: PerturbationBounds,
    /// Global seed of the per-frame generators (`--seed`).
    pub seed: u64,
    /// Manifest frames per shard F (`--frames-per-shard`).
    pub frames_per_shard: u32,
    /// `[W, H]` when `--resize` was given.
    pub resize: Option<[u32; 2]>,
    /// The geometry source and its settings (e.g. `{"source": "depth"}`).
    pub geometry: serde_json::Value,
    /// The renderer of the views and its parameters (`{"kind": "mesh", ...}`); absent for
    /// the point splat, so points banks keep their bytes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub render: Option<crate::render::Renderer>,
    /// How the views' holes were filled (`generate --fill-holes`); absent for black holes,
    /// so banks made without it keep their bytes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fill_holes: Option<crate::fill::FillHoles>,
    /// Where the views came from when `viewbank replace-views` put images rendered elsewhere
    /// in place of the synthesized ones (the BLAKE3 of those files); absent for generated
    /// banks, so they keep their bytes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub replaced_views: Option<ReplacedViews>,
    /// The input's own settings when it is not viewbank's directory format (a LeRobot
    /// dataset: cameras, frame selection, chunk, calibration route, task strings); absent
    /// otherwise, so directory banks keep their bytes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source: Option<serde_json::Value>,
}

impl BankConfig {
    /// Canonical JSON: sorted keys, compact.
    pub fn canonical_json(&self) -> String {
        let v = serde_json::to_value(self).unwrap_or(serde_json::Value::Null);
        serde_json::to_string(&v).unwrap_or_default()
    }

    /// Parses a config from JSON text.
    pub fn from_json(text: &str) -> Result<Self, String> {
        serde_json::from_str(text).map_err(|e| format!("bad config JSON ({e})"))
    }

    /// A short description of the settings that differ from `other`, e.g. `seed: 0 vs 1`.
    pub fn diff(&self, other: &BankConfig) -> String {
        let a = serde_json::to_value(self).unwrap_or_default();
        let b = serde_json::to_value(other).unwrap_or_default();
        let (Some(a), Some(b)) = (a.as_object(), b.as_object()) else {
            return "unreadable config".into();
        };
        let mut keys: Vec<&String> = a.keys().chain(b.keys()).collect();
        keys.sort();
        keys.dedup();
        let diffs: Vec<String> = keys
            .into_iter()
            .filter(|k| a.get(*k) != b.get(*k))
            .map(|k| {
                let show =
                    |v: Option<&serde_json::Value>| v.map_or("-".to_string(), |v| v.to_string());
                format!("{k}: {} there vs {} now", show(b.get(k)), show(a.get(k)))
            })
            .collect();
        diffs.join(", ")
    }
}

/// The provenance of a bank's views when `viewbank replace-views` put images rendered
/// elsewhere in place of the synthesized ones (`crate::replace`).
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct ReplacedViews {
    /// BLAKE3 (hex) of every replacement file, in bank order: for each written frame and view,
    /// the file's path relative to `--from` and its bytes, each length-prefixed.
    pub blake3: String,
}
