//! Sensor depth from lerobot 0.6 depth features (`info.is_depth_map`): which depth feature
//! belongs to which camera (`--depth-key [CAMERA=]DEPTH_KEY`), checked once when the dataset is
//! opened, and where a row's depth is (a depth video's time, or a depth image in the data
//! parquet). docs/LEROBOT.md, "Sensor depth".

use super::episodes::Episode;
use super::info::{DepthInfo, Feature, Info};
use super::rows::RowData;
use super::{LeRobotOptions, Opened};
use crate::error::{Error, Result};
use crate::input::frame::DepthAt;
use crate::input::video::TOLERANCE_S;
use std::path::PathBuf;

/// The depth feature of one camera.
#[derive(Clone, Debug)]
pub(super) struct DepthPlan {
    /// The depth feature's key.
    pub(super) key: String,
    /// Its `info`: the video's quantization, the image's unit.
    pub(super) info: DepthInfo,
}

/// What a frame's depth fields become: its file and where in it.
pub(super) struct DepthOf {
    pub(super) file: PathBuf,
    pub(super) at: DepthAt,
}

/// Pairs each camera of the run (`cameras`, in order) with its `--depth-key`, or with none
/// when no `--depth-key` is given. Usage errors ([`Error::Config`]): a key for a camera that is
/// not in the run, a key without `CAMERA=` when the run has several cameras, a camera given
/// twice, a camera left without a key. A key that is not a depth feature, or whose size is
/// not its camera's, is an [`Error::Dataset`] naming it and what was expected.
pub(super) fn pair_depth(
    cameras: &[String],
    info: &Info,
    opts: &LeRobotOptions,
) -> Result<Vec<Option<DepthPlan>>> {
    let mut paired: Vec<Option<String>> = vec![None; cameras.len()];
    for d in &opts.depth_keys {
        let slot = match &d.camera {
            Some(c) => cameras.iter().position(|k| k == c).ok_or_else(|| {
                Error::Config(format!(
                    "--depth-key {c}={}: `{c}` is not a camera of this run (its cameras: {})",
                    d.column,
                    cameras.join(", ")
                ))
            })?,
            None if cameras.len() == 1 => 0,
            None => {
                return Err(Error::Config(format!(
                    "--depth-key {}: the run has {} cameras ({}); name the camera: --depth-key CAMERA={}",
                    d.column,
                    cameras.len(),
                    cameras.join(", "),
                    d.column
                )));
            }
        };
        if let Some(before) = paired[slot].replace(d.column.clone()) {
            return Err(Error::Config(format!(
                "camera `{}` is given two depth keys (--depth-key {before} and {}); give one",
                cameras[slot], d.column
            )));
        }
    }
    if opts.depth_keys.is_empty() {
        return Ok(vec![None; cameras.len()]);
    }
    cameras
        .iter()
        .zip(paired)
        .map(|(cam, key)| {
            let key = key.ok_or_else(|| {
                Error::Config(format!(
                    "camera `{cam}` has no --depth-key: sensor depth replaces --model for every camera of the run; give --depth-key {cam}=DEPTH_KEY, or leave the camera out with --camera"
                ))
            })?;
            depth_plan(cam, &key, info).map(Some)
        })
        .collect()
}

fn depth_plan(camera: &str, key: &str, info: &Info) -> Result<DepthPlan> {
    let feature = info
        .feature(key, "depth map (info.is_depth_map)", Feature::is_depth)?
        .clone();
    let cam = &info.features[camera];
    let (want, got) = (cam.image_size(), feature.image_size());
    let ok = feature.shape.len() == 3 && feature.len() == cam.len() / 3 && got == want;
    if !ok {
        let size = |s: Option<(u32, u32)>| s.map_or("?".into(), |(w, h)| format!("{w}x{h}"));
        return Err(Error::Dataset {
            msg: format!(
                "depth feature `{key}` has shape {:?} ({}); expected the size of camera `{camera}`, {} with one channel",
                feature.shape,
                size(got),
                size(want)
            ),
            path: info.path.clone(),
        });
    }
    let Some(depth) = feature.depth else {
        return Err(Error::Internal(format!("`{key}` has no depth info")));
    };
    Ok(DepthPlan {
        key: key.to_string(),
        info: depth,
    })
}

impl Opened {
    /// Where the depth of episode `e`'s row `row` (global `index`) is: the depth video's frame
    /// at the row's time (inside the episode's span, as for the RGB video), or the depth image
    /// column of the data parquet.
    pub(super) fn depth_of(
        &self,
        plan: &DepthPlan,
        e: &Episode,
        row: &RowData,
        index: u64,
    ) -> std::result::Result<DepthOf, String> {
        let Some(v) = e.videos.get(&plan.key) else {
            return Ok(DepthOf {
                file: e.data_file.clone(),
                at: DepthAt::ParquetRow {
                    column: plan.key.clone(),
                    index,
                    unit_m: plan.info.unit_m,
                },
            });
        };
        let (t, span) = (
            f64::from(row.timestamp),
            v.to_timestamp_s - v.from_timestamp_s,
        );
        if !(t > -TOLERANCE_S && t < span - 0.5 / self.info.fps) {
            return Err(format!(
                "timestamp {t} s (row index {index}) is outside the episode's {span:.4} s span of its `{}` depth video",
                plan.key
            ));
        }
        Ok(DepthOf {
            file: v.file.clone(),
            at: DepthAt::VideoTime {
                time_s: v.from_timestamp_s + t,
                quantization: plan.info.quantization,
            },
        })
    }
}
