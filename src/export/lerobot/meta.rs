//! The dataset's metadata, written once every row is: `meta/info.json`, `meta/stats.json`
//! (the episodes' statistics aggregated), `meta/tasks.parquet` and
//! `meta/episodes/chunk-000/file-000.parquet` (docs/EXPORT.md, "Layout").

use super::{CHUNKS_SIZE, DATA_FILES_SIZE_MB, EpisodeMeta, LeRobotWriter, VIDEO_FILES_SIZE_MB};
use crate::error::{Error, Result};
use crate::export::stats::{FeatureStats, StatShape, aggregate};
use crate::export::table::{Col, Table, write_table};
use serde_json::{Value, json};
use std::collections::HashMap;
use std::path::Path;

impl LeRobotWriter<'_> {
    /// Feature keys in stats order: the cameras, then the numeric features.
    fn stat_keys(&self) -> Vec<String> {
        self.videos
            .iter()
            .map(|v| v.key.clone())
            .chain(self.numerics.iter().map(|n| n.key.clone()))
            .collect()
    }

    pub(super) fn write_meta(&self) -> Result<()> {
        let meta = self.root.join("meta");
        std::fs::create_dir_all(&meta).map_err(|e| Error::io("creating", &meta, e))?;
        let keys = self.stat_keys();
        // stats.json
        let mut stats = serde_json::Map::new();
        for (i, key) in keys.iter().enumerate() {
            let parts: Vec<FeatureStats> =
                self.episodes.iter().map(|e| e.stats[i].clone()).collect();
            if let Some(agg) = aggregate(&parts) {
                stats.insert(key.clone(), agg.to_json());
            }
        }
        write_json(&meta.join("stats.json"), &Value::Object(stats))?;
        write_json(&meta.join("info.json"), &self.info())?;
        self.write_tasks(&meta)?;
        self.write_episodes(&meta, &keys)
    }

    fn info(&self) -> Value {
        let mut features = serde_json::Map::new();
        for v in &self.videos {
            features.insert(
                v.key.clone(),
                json!({
                    "dtype": "video",
                    "shape": [self.plan.height, self.plan.width, 3],
                    "names": ["height", "width", "channels"],
                    "info": {
                        "video.height": self.plan.height,
                        "video.width": self.plan.width,
                        "video.codec": codec_name(self.encoder),
                        "video.pix_fmt": "yuv420p",
                        "video.is_depth_map": false,
                        "video.fps": self.plan.fps,
                        "video.channels": 3,
                        "has_audio": false
                    }
                }),
            );
        }
        for n in &self.numerics {
            features.insert(n.key.clone(), n.info());
        }
        json!({
            "codebase_version": "v3.0",
            "robot_type": null,
            "total_episodes": self.episodes.len(),
            "total_frames": self.index,
            "total_tasks": self.plan.tasks.len(),
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": DATA_FILES_SIZE_MB,
            "video_files_size_in_mb": VIDEO_FILES_SIZE_MB,
            "fps": self.plan.fps,
            "splits": {"train": format!("0:{}", self.episodes.len())},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
            "features": features,
        })
    }

    fn write_tasks(&self, meta: &Path) -> Result<()> {
        let mut t = Table::default();
        t.push(
            "task_index",
            Col::I64(self.plan.tasks.keys().copied().collect()),
        );
        t.push(
            "__index_level_0__",
            Col::LargeStr(self.plan.tasks.values().cloned().collect()),
        );
        let pandas = json!({
            "index_columns": ["__index_level_0__"],
            "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
            "columns": [
                {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
                {"name": null, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}
            ],
            "attributes": {},
            "creator": {"library": "viewbank", "version": crate::TOOL_VERSION},
            "pandas_version": "2.2.0"
        });
        write_table(
            &meta.join("tasks.parquet"),
            &t,
            HashMap::from([("pandas".to_string(), pandas.to_string())]),
        )
    }

    fn write_episodes(&self, meta: &Path, keys: &[String]) -> Result<()> {
        let eps = &self.episodes;
        let mut t = Table::default();
        let ints = |f: &dyn Fn(&EpisodeMeta) -> i64| Col::I64(eps.iter().map(f).collect());
        t.push("episode_index", ints(&|e| e.episode_index));
        t.push(
            "tasks",
            Col::ListStr(eps.iter().map(|e| e.tasks.clone()).collect()),
        );
        t.push("length", ints(&|e| e.length as i64));
        t.push(
            "data/chunk_index",
            ints(&|e| (e.data_seq / CHUNKS_SIZE) as i64),
        );
        t.push(
            "data/file_index",
            ints(&|e| (e.data_seq % CHUNKS_SIZE) as i64),
        );
        t.push("dataset_from_index", ints(&|e| e.from_index));
        t.push(
            "dataset_to_index",
            ints(&|e| e.from_index + e.length as i64),
        );
        for (vi, v) in self.videos.iter().enumerate() {
            let p = format!("videos/{}/", v.key);
            t.push(
                format!("{p}chunk_index"),
                ints(&|e| (e.videos[vi].0 / CHUNKS_SIZE) as i64),
            );
            t.push(
                format!("{p}file_index"),
                ints(&|e| (e.videos[vi].0 % CHUNKS_SIZE) as i64),
            );
            t.push(
                format!("{p}from_timestamp"),
                Col::F64(eps.iter().map(|e| e.videos[vi].1).collect()),
            );
            t.push(
                format!("{p}to_timestamp"),
                Col::F64(eps.iter().map(|e| e.videos[vi].2).collect()),
            );
        }
        for (i, key) in keys.iter().enumerate() {
            let s = |e: &EpisodeMeta| e.stats[i].clone();
            let shape = eps.first().map(|e| e.stats[i].shape);
            let col = |f: &dyn Fn(&FeatureStats) -> Vec<f64>| -> Col {
                let rows: Vec<Vec<f64>> = eps.iter().map(|e| f(&s(e))).collect();
                match shape {
                    Some(StatShape::Image) => Col::ChannelsF64(rows),
                    _ => Col::ListF64(rows),
                }
            };
            let ext = |f: &dyn Fn(&FeatureStats) -> Vec<f64>| -> Col {
                match shape {
                    Some(StatShape::Int) => Col::ListI64(
                        eps.iter()
                            .map(|e| f(&s(e)).iter().map(|&x| x as i64).collect())
                            .collect(),
                    ),
                    _ => col(f),
                }
            };
            let p = format!("stats/{key}/");
            t.push(format!("{p}min"), ext(&|s| s.min.clone()));
            t.push(format!("{p}max"), ext(&|s| s.max.clone()));
            t.push(format!("{p}mean"), col(&|s| s.mean.clone()));
            t.push(format!("{p}std"), col(&|s| s.std.clone()));
            t.push(
                format!("{p}count"),
                Col::ListI64(eps.iter().map(|e| vec![e.stats[i].count as i64]).collect()),
            );
            for (q, (name, _)) in crate::export::stats::QUANTILES.iter().enumerate() {
                t.push(format!("{p}{name}"), col(&|s| s.quantiles[q].clone()));
            }
        }
        t.push("meta/episodes/chunk_index", ints(&|_| 0));
        t.push("meta/episodes/file_index", ints(&|_| 0));
        write_table(
            &meta
                .join("episodes")
                .join("chunk-000")
                .join("file-000.parquet"),
            &t,
            HashMap::new(),
        )
    }
}

fn codec_name(encoder: &str) -> &'static str {
    match encoder {
        "libx264" => "h264",
        _ => "av1",
    }
}

fn write_json(path: &Path, v: &Value) -> Result<()> {
    let mut text = serde_json::to_string_pretty(v)
        .map_err(|e| Error::Internal(format!("serializing {}: {e}", path.display())))?;
    text.push('\n');
    std::fs::write(path, text).map_err(|e| Error::io("writing", path, e))
}
