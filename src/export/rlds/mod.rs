//! `export --to rlds`: a bank as an RLDS dataset the way TFDS writes one (docs/EXPORT.md,
//! "RLDS"): TFRecord shards of `tf.train.Example`s, one per episode, with the step features
//! stacked (`steps/...`) and the episode's (`episode_metadata/...`), plus `features.json`
//! and `dataset_info.json` ([`meta`]). The original episodes come first, then one augmented
//! copy of every episode per view slot (episode `k·E + e`), as in the LeRobot export; images
//! are PNG, so every exported frame is the bank's exactly.
//!
//! Written in one pass per copy over the bank ([`super::rows::Rows`]); memory holds one
//! episode's PNG-encoded images and at most [`RAW_BATCH`] raw ones waiting to be encoded (in
//! parallel). A shard file rolls over once it holds `shard_bytes`; files are
//! named `-XXXXX-of-YYYYY` when their number is known, at the end.

pub mod meta;

use super::plan::ExportPlan;
use super::rows::{Row, Rows};
use crate::error::{Error, Result};
use crate::input::rlds::example::{self, Feature};
use crate::input::rlds::tfrecord;
use crate::progress::Progress;
use meta::Leaf;
use rayon::prelude::*;
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

/// The default size at which a shard file rolls over (TFDS aims at 64 MiB to 1 GiB).
pub const DEFAULT_SHARD_MB: f64 = 256.0;

/// Raw images gathered before they are PNG-encoded together, in parallel.
pub const RAW_BATCH: usize = 16;

/// What an RLDS export wrote.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct RldsFiles {
    /// TFRecord shard files.
    pub shards: usize,
    /// Episodes in each shard, in order (`shardLengths`).
    pub shard_lengths: Vec<u64>,
    /// Bytes of all shards.
    pub bytes: u64,
}

/// One episode being gathered: its features, step by step.
struct EpisodeBuf {
    copy: usize,
    pos: usize,
    steps: usize,
    /// Per exported camera: the PNGs of its images and masks, in step order.
    images: Vec<Vec<Vec<u8>>>,
    masks: Vec<Vec<Vec<u8>>>,
    /// Raw images waiting to be encoded: (camera, is a mask, pixels), in push order.
    raw: Vec<(usize, bool, Vec<u8>)>,
    state: Vec<f32>,
    action: Vec<f32>,
    texts: Vec<Vec<u8>>,
    cam_from_robot: Vec<Vec<f32>>,
    intrinsics: Vec<Vec<f32>>,
}

/// Writes an [`ExportPlan`] as an RLDS dataset into a temporary directory.
pub struct RldsWriter<'a> {
    root: PathBuf,
    bank: PathBuf,
    plan: &'a ExportPlan,
    name: String,
    masks: bool,
    shard_bytes: u64,
    progress: &'a dyn Progress,
    /// The camera feature names (`steps/observation/{name}`), in the plan's order.
    keys: Vec<String>,
    /// Finished shards: temporary path and episodes.
    done: Vec<(PathBuf, u64)>,
    /// The open shard: its writer, path, episodes and bytes.
    open: Option<(std::io::BufWriter<std::fs::File>, PathBuf, u64, u64)>,
    bytes: u64,
}

fn png(rgb: &[u8], width: u32, height: u32, channels: u8) -> Result<Vec<u8>> {
    use image::ImageEncoder;
    let color = if channels == 1 {
        image::ExtendedColorType::L8
    } else {
        image::ExtendedColorType::Rgb8
    };
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new(&mut out)
        .write_image(rgb, width, height, color)
        .map_err(|e| Error::Internal(format!("encoding a {width}x{height} PNG: {e}")))?;
    Ok(out)
}

fn mat<const R: usize, const C: usize>(
    m: &nalgebra::SMatrix<f64, R, C>,
) -> impl Iterator<Item = f32> + '_ {
    (0..R * C).map(move |i| m[(i / C, i % C)] as f32)
}

impl<'a> RldsWriter<'a> {
    /// A writer of `plan` into the (empty, temporary) directory `root`.
    pub fn new(
        root: &Path,
        bank: &Path,
        plan: &'a ExportPlan,
        name: &str,
        masks: bool,
        shard_bytes: u64,
        progress: &'a dyn Progress,
    ) -> Self {
        RldsWriter {
            root: root.to_path_buf(),
            bank: bank.to_path_buf(),
            plan,
            name: name.to_string(),
            masks,
            shard_bytes: shard_bytes.max(1),
            progress,
            keys: plan.cameras.iter().map(|(_, c)| plan.rlds_key(c)).collect(),
            done: Vec::new(),
            open: None,
            bytes: 0,
        }
    }

    /// Writes every copy, then the metadata. Returns what was written.
    pub fn write(mut self) -> Result<RldsFiles> {
        let mut current: Option<EpisodeBuf> = None;
        for copy in 0..=self.plan.views {
            for row in Rows::open(&self.bank, self.plan.source.clone())? {
                let row = row?;
                let Some(pos) = self.plan.position(row.episode) else {
                    continue; // a dropped episode
                };
                if current
                    .as_ref()
                    .is_none_or(|c| (c.copy, c.pos) != (copy, pos))
                {
                    if let Some(done) = current.take() {
                        self.end_episode(done)?;
                    }
                    current = Some(self.begin_episode(copy, pos));
                }
                if let Some(ep) = current.as_mut() {
                    self.push_row(ep, &row)?;
                }
                self.progress.frame_done(1, false);
            }
        }
        if let Some(done) = current.take() {
            self.end_episode(done)?;
        }
        self.close_shard()?;
        self.finish()
    }

    fn begin_episode(&self, copy: usize, pos: usize) -> EpisodeBuf {
        let n = self.plan.cameras.len();
        EpisodeBuf {
            copy,
            pos,
            steps: 0,
            images: vec![Vec::new(); n],
            masks: vec![Vec::new(); n],
            raw: Vec::new(),
            state: Vec::new(),
            action: Vec::new(),
            texts: Vec::new(),
            cam_from_robot: vec![Vec::new(); n],
            intrinsics: vec![Vec::new(); n],
        }
    }

    /// PNG-encodes the raw images waiting, in parallel, into their cameras' lists.
    fn encode_raw(&self, ep: &mut EpisodeBuf) -> Result<()> {
        let (w, h) = (self.plan.width, self.plan.height);
        let raw = std::mem::take(&mut ep.raw);
        let pngs: Vec<Vec<u8>> = raw
            .par_iter()
            .map(|(_, mask, px)| png(px, w, h, if *mask { 1 } else { 3 }))
            .collect::<Result<_>>()?;
        for ((c, mask, _), p) in raw.into_iter().zip(pngs) {
            if mask {
                ep.masks[c].push(p);
            } else {
                ep.images[c].push(p);
            }
        }
        Ok(())
    }

    fn push_row(&self, ep: &mut EpisodeBuf, row: &Row) -> Result<()> {
        let copy = ep.copy;
        ep.steps += 1;
        let first = &row.frames[0].record;
        if let Some(s) = self.plan.state_len {
            let v = first.state.as_deref().unwrap_or_default();
            ep.state
                .extend((0..s).map(|i| v.get(i).copied().unwrap_or(0.0)));
        }
        if let Some(d) = self.plan.action_len {
            let a = first.actions.as_deref().unwrap_or_default();
            ep.action
                .extend((0..d).map(|i| a.get(i).copied().unwrap_or(0.0)));
        }
        ep.texts.push(row.task.as_bytes().to_vec());
        for (c, (pos, _)) in self.plan.cameras.iter().enumerate() {
            let rec = &row.frames[*pos].record;
            let (rgb, cam_from_robot) = if copy == 0 {
                (&rec.source_image, &rec.cam_from_robot)
            } else {
                (&rec.views[copy - 1], &rec.cam_k_from_robot[copy - 1])
            };
            ep.raw.push((c, false, rgb.clone()));
            if self.masks {
                let mask = if copy == 0 {
                    vec![255u8; rgb.len() / 3]
                } else {
                    rec.masks[copy - 1]
                        .iter()
                        .map(|&m| if m != 0 { 255 } else { 0 })
                        .collect()
                };
                ep.raw.push((c, true, mask));
            }
            ep.cam_from_robot[c].extend(mat(cam_from_robot));
            ep.intrinsics[c].extend(mat(&rec.intrinsics.matrix()));
        }
        if ep.raw.len() >= RAW_BATCH {
            self.encode_raw(ep)?;
        }
        Ok(())
    }

    /// The step and episode features of the dataset (features.json), in key order.
    fn leaves(&self) -> (meta::Leaves, meta::Leaves) {
        let (w, h) = (self.plan.width, self.plan.height);
        let mut steps = Vec::new();
        for key in &self.keys {
            let png = |channels| Leaf::Png {
                height: h,
                width: w,
                channels,
            };
            steps.push((format!("observation/{key}"), png(3)));
            let t = |shape: Vec<usize>| Leaf::Tensor {
                shape,
                dtype: "float32",
            };
            steps.push((format!("viewbank/{key}/cam_from_robot"), t(vec![4, 4])));
            steps.push((format!("viewbank/{key}/intrinsics"), t(vec![3, 3])));
            if self.masks {
                steps.push((format!("viewbank/{key}/mask"), png(1)));
            }
        }
        if let Some(s) = self.plan.state_len {
            let leaf = Leaf::Tensor {
                shape: vec![s],
                dtype: "float32",
            };
            steps.push(("observation/state".into(), leaf));
        }
        if let Some(d) = self.plan.action_len {
            let leaf = Leaf::Tensor {
                shape: vec![d],
                dtype: "float32",
            };
            steps.push(("action".into(), leaf));
        }
        steps.push(("language_instruction".into(), Leaf::Text));
        for k in ["is_first", "is_last", "is_terminal"] {
            steps.push((k.into(), Leaf::Scalar { dtype: "bool" }));
        }
        for k in ["reward", "discount"] {
            steps.push((k.into(), Leaf::Scalar { dtype: "float32" }));
        }
        steps.push(("viewbank/view".into(), Leaf::Scalar { dtype: "int32" }));
        let episode = vec![
            ("file_path".into(), Leaf::Text),
            ("viewbank/source_episode".into(), Leaf::Text),
            (
                "viewbank/source_episode_index".into(),
                Leaf::Scalar { dtype: "int64" },
            ),
            ("viewbank/view".into(), Leaf::Scalar { dtype: "int32" }),
        ];
        (steps, episode)
    }

    fn end_episode(&mut self, mut ep: EpisodeBuf) -> Result<()> {
        self.encode_raw(&mut ep)?;
        let t = ep.steps;
        let name = &self.plan.episodes[ep.pos].name;
        let mut f: BTreeMap<String, Feature> = BTreeMap::new();
        for (c, key) in self.keys.iter().enumerate() {
            f.insert(
                format!("steps/observation/{key}"),
                Feature::from_bytes(std::mem::take(&mut ep.images[c])),
            );
            if self.masks {
                f.insert(
                    format!("steps/viewbank/{key}/mask"),
                    Feature::from_bytes(std::mem::take(&mut ep.masks[c])),
                );
            }
            f.insert(
                format!("steps/viewbank/{key}/cam_from_robot"),
                Feature::from_floats(ep.cam_from_robot[c].clone()),
            );
            f.insert(
                format!("steps/viewbank/{key}/intrinsics"),
                Feature::from_floats(ep.intrinsics[c].clone()),
            );
        }
        if self.plan.state_len.is_some() {
            f.insert(
                "steps/observation/state".into(),
                Feature::from_floats(ep.state),
            );
        }
        if self.plan.action_len.is_some() {
            f.insert("steps/action".into(), Feature::from_floats(ep.action));
        }
        f.insert(
            "steps/language_instruction".into(),
            Feature::from_bytes(ep.texts),
        );
        let flag = |on: &dyn Fn(usize) -> bool| (0..t).map(|i| i64::from(on(i))).collect();
        f.insert(
            "steps/is_first".into(),
            Feature::from_ints(flag(&|i| i == 0)),
        );
        f.insert(
            "steps/is_last".into(),
            Feature::from_ints(flag(&|i| i + 1 == t)),
        );
        f.insert("steps/is_terminal".into(), Feature::from_ints(vec![0; t]));
        f.insert("steps/reward".into(), Feature::from_floats(vec![0.0; t]));
        f.insert("steps/discount".into(), Feature::from_floats(vec![1.0; t]));
        f.insert(
            "steps/viewbank/view".into(),
            Feature::from_ints(vec![ep.copy as i64; t]),
        );
        let file_path = if ep.copy == 0 {
            name.clone()
        } else {
            format!("{name}#view{}", ep.copy)
        };
        f.insert(
            "episode_metadata/file_path".into(),
            Feature::from_bytes(vec![file_path.into_bytes()]),
        );
        f.insert(
            "episode_metadata/viewbank/source_episode".into(),
            Feature::from_bytes(vec![name.as_bytes().to_vec()]),
        );
        f.insert(
            "episode_metadata/viewbank/source_episode_index".into(),
            Feature::from_ints(vec![ep.pos as i64]),
        );
        f.insert(
            "episode_metadata/viewbank/view".into(),
            Feature::from_ints(vec![ep.copy as i64]),
        );
        self.write_record(&tfrecord::frame(&example::encode(f)))
    }

    fn write_record(&mut self, record: &[u8]) -> Result<()> {
        if self
            .open
            .as_ref()
            .is_some_and(|(_, _, n, b)| *n > 0 && *b >= self.shard_bytes)
        {
            self.close_shard()?;
        }
        if self.open.is_none() {
            let path = self.root.join(format!(".shard-{:05}", self.done.len()));
            let file = std::fs::File::create(&path).map_err(|e| Error::io("creating", &path, e))?;
            self.open = Some((std::io::BufWriter::new(file), path, 0, 0));
        }
        if let Some((w, path, n, b)) = self.open.as_mut() {
            w.write_all(record)
                .map_err(|e| Error::io("writing", &*path, e))?;
            *n += 1;
            *b += record.len() as u64;
            self.bytes += record.len() as u64;
        }
        Ok(())
    }

    fn close_shard(&mut self) -> Result<()> {
        if let Some((w, path, n, _)) = self.open.take() {
            let file = w
                .into_inner()
                .map_err(|e| Error::io("writing", &path, e.into_error()))?;
            file.sync_all()
                .map_err(|e| Error::io("syncing", &path, e))?;
            self.done.push((path, n));
        }
        Ok(())
    }

    /// Names the shards, writes features.json and dataset_info.json.
    fn finish(self) -> Result<RldsFiles> {
        let n = self.done.len();
        for (i, (path, _)) in self.done.iter().enumerate() {
            let to = self.root.join(meta::shard_name(&self.name, i, n));
            std::fs::rename(path, &to).map_err(|e| Error::io("renaming into", &to, e))?;
        }
        let lengths: Vec<u64> = self.done.iter().map(|(_, n)| *n).collect();
        let (steps, episode) = self.leaves();
        let write_json = |file: &str, v: &serde_json::Value| -> Result<()> {
            let path = self.root.join(file);
            let text = serde_json::to_string_pretty(v)
                .map_err(|e| Error::Internal(format!("{file}: {e}")))?;
            std::fs::write(&path, text).map_err(|e| Error::io("writing", &path, e))
        };
        write_json("features.json", &meta::features_json(&steps, &episode))?;
        let description = format!(
            "viewbank export: {} original episodes and {} augmented copies of each (docs/EXPORT.md)",
            self.plan.episodes.len(),
            self.plan.views
        );
        write_json(
            "dataset_info.json",
            &meta::dataset_info(&self.name, &description, &lengths, self.bytes),
        )?;
        Ok(RldsFiles {
            shards: n,
            shard_lengths: lengths,
            bytes: self.bytes,
        })
    }
}
