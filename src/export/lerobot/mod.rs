//! Writes a LeRobot v3.0 dataset (docs/EXPORT.md): the original episodes, then for each view
//! slot k one copy of every episode whose camera frames are view k. The bank is read once per
//! copy (one shard in memory); one video encoder per camera at a time; data and video files
//! roll over at lerobot's size limits, at episode boundaries.

mod meta;

use super::ffmpeg::Encoder;
use super::plan::{EpisodePlan, ExportPlan};
use super::rows::{Row, Rows};
use super::stats::{FeatureStats, ImageStats, StatShape, ValueStats};
use super::table::{Col, ParquetOut, Table};
use crate::error::{Error, Result};
use crate::progress::Progress;
use serde_json::{Value, json};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// Files per chunk directory (lerobot's `chunks_size`).
pub const CHUNKS_SIZE: usize = 1000;
/// A data parquet file is closed once it holds this many MB (lerobot's default).
pub const DATA_FILES_SIZE_MB: u64 = 100;
/// A video file is closed once it holds this many MB (lerobot's default).
pub const VIDEO_FILES_SIZE_MB: u64 = 200;

/// Rows buffered before they go to the data parquet as a batch.
const BATCH_ROWS: usize = 1024;

/// The kind of a numeric (non-video) feature.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Kind {
    Int,
    F32Scalar,
    Vector(usize),
    Matrix(usize, usize),
}

/// A numeric feature: its key, kind and the per-episode statistics collector.
struct Numeric {
    key: String,
    kind: Kind,
    stats: ValueStats,
}

impl Numeric {
    fn new(key: impl Into<String>, kind: Kind) -> Self {
        let (shape, slots) = match kind {
            Kind::Int => (StatShape::Int, 1),
            Kind::F32Scalar => (StatShape::Vector, 1),
            Kind::Vector(n) => (StatShape::Vector, n),
            Kind::Matrix(_, c) => (StatShape::Vector, c),
        };
        Numeric {
            key: key.into(),
            kind,
            stats: ValueStats::new(shape, slots),
        }
    }

    fn info(&self) -> Value {
        match self.kind {
            Kind::Int => json!({"dtype": "int64", "shape": [1], "names": null}),
            Kind::F32Scalar => json!({"dtype": "float32", "shape": [1], "names": null}),
            Kind::Vector(n) => json!({"dtype": "float32", "shape": [n],
                "names": (0..n).map(|i| format!("{}_{i}", self.key.rsplit('.').next().unwrap_or("v"))).collect::<Vec<_>>()}),
            Kind::Matrix(r, c) => {
                json!({"dtype": "float32", "shape": [r, c], "names": ["row", "col"]})
            }
        }
    }

    fn hf(&self) -> Value {
        match self.kind {
            Kind::Int => json!({"dtype": "int64", "_type": "Value"}),
            Kind::F32Scalar => json!({"dtype": "float32", "_type": "Value"}),
            Kind::Vector(n) => {
                json!({"feature": {"dtype": "float32", "_type": "Value"}, "length": n, "_type": "List"})
            }
            Kind::Matrix(r, c) => json!({"shape": [r, c], "dtype": "float32", "_type": "Array2D"}),
        }
    }
}

/// One row's values of the numeric features, in feature order.
type RowValues = Vec<Vec<f64>>;

/// Column buffers of the data parquet.
struct DataBuffer {
    values: Vec<Vec<f64>>,
}

/// A camera's (or a camera's mask's) current video file.
struct Video {
    key: String,
    /// The camera (position in the plan's cameras) whose frames, or mask, this video holds.
    camera: usize,
    /// Whether it holds the camera's validity mask instead of its frames.
    mask: bool,
    encoder: Option<Encoder>,
    file_seq: usize,
    frames_in_file: u64,
    stats: ImageStats,
    files: usize,
}

/// What one exported episode's metadata row holds.
struct EpisodeMeta {
    episode_index: i64,
    tasks: Vec<String>,
    length: usize,
    data_seq: usize,
    from_index: i64,
    videos: Vec<(usize, f64, f64)>,
    stats: Vec<FeatureStats>,
}

/// The writer of one export.
pub struct LeRobotWriter<'a> {
    root: PathBuf,
    plan: &'a ExportPlan,
    bank: PathBuf,
    encoder: &'static str,
    numerics: Vec<Numeric>,
    videos: Vec<Video>,
    data: Option<ParquetOut>,
    data_seq: usize,
    data_files: usize,
    buffer: DataBuffer,
    index: i64,
    current: Option<EpisodeMeta>,
    episodes: Vec<EpisodeMeta>,
    task_index: BTreeMap<String, i64>,
    progress: &'a dyn Progress,
}

/// Files written by an export, by kind.
#[derive(Clone, Debug, serde::Serialize)]
pub struct WrittenFiles {
    /// Data parquet files.
    pub data: usize,
    /// MP4 files, all cameras together.
    pub videos: usize,
}

fn seq_path(seq: usize) -> String {
    format!(
        "chunk-{:03}/file-{:03}",
        seq / CHUNKS_SIZE,
        seq % CHUNKS_SIZE
    )
}

impl<'a> LeRobotWriter<'a> {
    /// A writer of `plan` into the (empty, temporary) directory `root`.
    pub fn new(
        root: &Path,
        bank: &Path,
        plan: &'a ExportPlan,
        encoder: &'static str,
        masks: bool,
        progress: &'a dyn Progress,
    ) -> Self {
        let mut numerics = Vec::new();
        if let Some(s) = plan.state_len {
            numerics.push(Numeric::new("observation.state", Kind::Vector(s)));
        }
        if let Some(d) = plan.action_len {
            numerics.push(Numeric::new("action", Kind::Vector(d)));
        }
        for (_, name) in &plan.cameras {
            let cam = plan.lerobot_key(name);
            numerics.push(Numeric::new(
                format!("viewbank.{cam}.cam_from_robot"),
                Kind::Matrix(4, 4),
            ));
            numerics.push(Numeric::new(
                format!("viewbank.{cam}.intrinsics"),
                Kind::Matrix(3, 3),
            ));
        }
        numerics.push(Numeric::new("viewbank.view", Kind::Int));
        numerics.push(Numeric::new("viewbank.source_episode_index", Kind::Int));
        numerics.push(Numeric::new("timestamp", Kind::F32Scalar));
        for k in ["frame_index", "episode_index", "index", "task_index"] {
            numerics.push(Numeric::new(k, Kind::Int));
        }
        let video = |key: String, camera: usize, mask: bool| Video {
            key,
            camera,
            mask,
            encoder: None,
            file_seq: 0,
            frames_in_file: 0,
            stats: ImageStats::default(),
            files: 0,
        };
        let mut videos: Vec<Video> = plan
            .cameras
            .iter()
            .enumerate()
            .map(|(c, (_, name))| video(plan.lerobot_key(name), c, false))
            .collect();
        if masks {
            for (c, (_, name)) in plan.cameras.iter().enumerate() {
                let key = plan.lerobot_key(name);
                videos.push(video(format!("viewbank.{key}.mask"), c, true));
            }
        }
        let task_index = plan.tasks.iter().map(|(i, t)| (t.clone(), *i)).collect();
        let n = numerics.len();
        LeRobotWriter {
            root: root.to_path_buf(),
            plan,
            bank: bank.to_path_buf(),
            encoder,
            numerics,
            videos,
            data: None,
            data_seq: 0,
            data_files: 0,
            buffer: DataBuffer {
                values: vec![Vec::new(); n],
            },
            index: 0,
            current: None,
            episodes: Vec::new(),
            task_index,
            progress,
        }
    }

    /// Writes every copy, then the metadata. Returns the files written.
    pub fn write(mut self) -> Result<WrittenFiles> {
        for copy in 0..=self.plan.views {
            let rows = Rows::open(&self.bank, self.plan.source.clone())?;
            for row in rows {
                let row = row?;
                let Some(pos) = self.plan.position(row.episode) else {
                    continue; // a dropped episode
                };
                let starts = self
                    .current
                    .as_ref()
                    .is_none_or(|c| c.episode_index != self.episode_index(copy, pos));
                if starts {
                    self.end_episode()?;
                    self.begin_episode(copy, pos)?;
                }
                self.write_row(copy, &row)?;
                self.progress.frame_done(1, false);
            }
        }
        self.end_episode()?;
        self.flush_data()?;
        if let Some(d) = self.data.take() {
            d.close()?;
        }
        for v in &mut self.videos {
            if let Some(e) = v.encoder.take() {
                e.finish()?;
            }
        }
        self.write_meta()?;
        Ok(WrittenFiles {
            data: self.data_files,
            videos: self.videos.iter().map(|v| v.files).sum(),
        })
    }

    fn episode_index(&self, copy: usize, pos: usize) -> i64 {
        (copy * self.plan.episodes.len() + pos) as i64
    }

    fn begin_episode(&mut self, copy: usize, pos: usize) -> Result<()> {
        let ep: &EpisodePlan = &self.plan.episodes[pos];
        // Roll the data file over at the size limit (between episodes, as lerobot does).
        if self
            .data
            .as_ref()
            .is_some_and(|d| d.bytes() as u64 + self.buffered_bytes() >= DATA_FILES_SIZE_MB << 20)
        {
            self.flush_data()?;
            if let Some(d) = self.data.take() {
                d.close()?;
            }
            self.data_seq += 1;
        }
        let mut videos = Vec::with_capacity(self.videos.len());
        for v in &mut self.videos {
            let full = v
                .encoder
                .as_ref()
                .is_some_and(|e| e.bytes_so_far() >= VIDEO_FILES_SIZE_MB << 20);
            if full {
                if let Some(e) = v.encoder.take() {
                    e.finish()?;
                }
                v.file_seq += 1;
                v.frames_in_file = 0;
            }
            if v.encoder.is_none() {
                let path = self
                    .root
                    .join("videos")
                    .join(&v.key)
                    .join(format!("{}.mp4", seq_path(v.file_seq)));
                if let Some(dir) = path.parent() {
                    std::fs::create_dir_all(dir).map_err(|e| Error::io("creating", dir, e))?;
                }
                v.encoder = Some(Encoder::start(
                    self.encoder,
                    &path,
                    self.plan.width,
                    self.plan.height,
                    self.plan.fps,
                )?);
                v.files += 1;
            }
            let from = v.frames_in_file as f64 / self.plan.fps as f64;
            let to = from + ep.rows as f64 / self.plan.fps as f64;
            videos.push((v.file_seq, from, to));
        }
        self.current = Some(EpisodeMeta {
            episode_index: self.episode_index(copy, pos),
            tasks: ep.tasks.clone(),
            length: 0,
            data_seq: self.data_seq,
            from_index: self.index,
            videos,
            stats: Vec::new(),
        });
        Ok(())
    }

    fn buffered_bytes(&self) -> u64 {
        self.buffer.values.iter().map(|v| v.len() as u64 * 4).sum()
    }

    fn write_row(&mut self, copy: usize, row: &Row) -> Result<()> {
        let fps = self.plan.fps as f64;
        let cur = self
            .current
            .as_mut()
            .ok_or_else(|| Error::Internal("a row outside an episode".into()))?;
        let frame_in_episode = cur.length as i64;
        let timestamp = match row.timestamp {
            Some(t) => {
                if (t as f64 - frame_in_episode as f64 / fps).abs() > 1e-4 {
                    return Err(Error::Export {
                        msg: format!(
                            "{}: frame {}: timestamp {t} s is not frame {frame_in_episode} at {fps} fps; the exported video has one frame per 1/fps",
                            self.bank.display(),
                            row.frames[0].id
                        ),
                    });
                }
                t
            }
            None => (frame_in_episode as f64 / fps) as f32,
        };
        let episode_index = cur.episode_index;
        cur.length += 1;
        let mut values: RowValues = Vec::with_capacity(self.numerics.len());
        let first = &row.frames[0].record;
        if self.plan.state_len.is_some() {
            values.push(f64s(first.state.as_deref().unwrap_or_default()));
        }
        if let Some(d) = self.plan.action_len {
            let a = first.actions.as_deref().unwrap_or_default();
            values.push(f64s(&a[..d.min(a.len())]));
        }
        for v in &mut self.videos {
            let rec = &row.frames[self.plan.cameras[v.camera].0].record;
            let rgb: std::borrow::Cow<[u8]> = match (v.mask, copy) {
                (false, 0) => (&rec.source_image[..]).into(),
                (false, k) => (&rec.views[k - 1][..]).into(),
                // The original frame is valid everywhere.
                (true, 0) => vec![255u8; rec.source_image.len()].into(),
                (true, k) => rec.masks[k - 1]
                    .iter()
                    .flat_map(|&m| [if m != 0 { 255u8 } else { 0 }; 3])
                    .collect::<Vec<u8>>()
                    .into(),
            };
            v.stats.push(&rgb);
            if let Some(e) = v.encoder.as_mut() {
                e.push(&rgb)?;
            }
            v.frames_in_file += 1;
        }
        for (pos, _) in &self.plan.cameras {
            let rec = &row.frames[*pos].record;
            let cam_from_robot = if copy == 0 {
                rec.cam_from_robot
            } else {
                rec.cam_k_from_robot[copy - 1]
            };
            let m: Vec<f64> = (0..16).map(|i| cam_from_robot[(i / 4, i % 4)]).collect();
            values.push(m);
            let k = rec.intrinsics.matrix();
            values.push((0..9).map(|i| k[(i / 3, i % 3)]).collect());
        }
        // LeRobot's episode_index, or the episode's position among the bank's (directory).
        let source_episode = row.episode;
        let task = *self.task_index.get(&row.task).unwrap_or(&0);
        values.push(vec![copy as f64]);
        values.push(vec![source_episode as f64]);
        values.push(vec![timestamp as f64]);
        values.push(vec![frame_in_episode as f64]);
        values.push(vec![episode_index as f64]);
        values.push(vec![self.index as f64]);
        values.push(vec![task as f64]);
        for (n, v) in self.numerics.iter_mut().zip(&values) {
            n.stats.push(v);
        }
        for (b, v) in self.buffer.values.iter_mut().zip(values) {
            b.extend(v);
        }
        self.index += 1;
        if self.buffer.values.last().map_or(0, Vec::len) >= BATCH_ROWS {
            self.flush_data()?;
        }
        Ok(())
    }

    fn end_episode(&mut self) -> Result<()> {
        let Some(mut cur) = self.current.take() else {
            return Ok(());
        };
        for v in &mut self.videos {
            cur.stats.push(v.stats.take());
        }
        for n in &mut self.numerics {
            cur.stats.push(n.stats.take());
        }
        self.episodes.push(cur);
        Ok(())
    }

    fn flush_data(&mut self) -> Result<()> {
        let rows = self.buffer.values.last().map_or(0, Vec::len);
        if rows == 0 {
            return Ok(());
        }
        let mut table = Table::default();
        for (n, vals) in self.numerics.iter().zip(&mut self.buffer.values) {
            let v = std::mem::take(vals);
            let col = match n.kind {
                Kind::Int => Col::I64(v.iter().map(|&x| x as i64).collect()),
                Kind::F32Scalar => Col::F32(v.iter().map(|&x| x as f32).collect()),
                Kind::Vector(k) => Col::FixedF32 {
                    n: k,
                    values: v.iter().map(|&x| x as f32).collect(),
                },
                Kind::Matrix(r, c) => Col::Array2dF32 {
                    rows: r,
                    cols: c,
                    values: v.iter().map(|&x| x as f32).collect(),
                },
            };
            table.push(n.key.clone(), col);
        }
        if self.data.is_none() {
            let path = self
                .root
                .join("data")
                .join(format!("{}.parquet", seq_path(self.data_seq)));
            self.data = Some(ParquetOut::new(&path, self.hf_metadata()));
            self.data_files += 1;
        }
        if let Some(d) = self.data.as_mut() {
            d.write(&table)?;
        }
        Ok(())
    }

    fn hf_metadata(&self) -> HashMap<String, String> {
        let features: serde_json::Map<String, Value> = self
            .numerics
            .iter()
            .map(|n| (n.key.clone(), n.hf()))
            .collect();
        let hf = json!({"info": {"features": features}});
        HashMap::from([("huggingface".to_string(), hf.to_string())])
    }
}

fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}
