//! One bank frame from a selected row and camera: id, where its pixels are (a video time or
//! an image column), calibration, task, action chunk with its validity, and the source row.

use super::Opened;
use super::camera_plan::CameraPlan;
use super::episodes::Episode;
use super::rows::RowData;
use crate::error::{Error, Result};
use crate::input::frame::{Actions, DepthAt, Frame, ImageAt, LeRobotRow};
use crate::input::video::TOLERANCE_S;
use std::collections::HashMap;
use std::path::Path;

impl Opened {
    pub(super) fn frame(
        &self,
        pos: usize,
        e: &Episode,
        j: u64,
        cam: &CameraPlan,
        data: &HashMap<u64, RowData>,
    ) -> Result<Frame> {
        let id = format!("{}/ep{:06}/{:06}", cam.key, e.index, j);
        let index = e.from_index + j;
        let err = |msg: String, path: &Path| Error::Frame {
            frame_id: id.clone(),
            msg: format!("episode {}, frame {j}: {msg}", e.index),
            path: path.to_path_buf(),
        };
        let row = data
            .get(&index)
            .ok_or_else(|| err(format!("no data row with index {index}"), &e.data_file))?;
        if row.episode_index != e.index as i64 || row.frame_index != j as i64 {
            return Err(err(
                format!(
                    "the row with index {index} is episode {} frame {}; the episode metadata puts episode {} frame {j} there",
                    row.episode_index, row.frame_index, e.index
                ),
                &e.data_file,
            ));
        }
        let (k, cam_from_robot) = self
            .calibration(cam, row)
            .map_err(|m| err(m, &e.data_file))?;
        let (image, image_at) = self
            .pixels_of(e, cam, row, index)
            .map_err(|m| err(m, &e.data_file))?;
        let depth = match &cam.depth {
            None => None,
            Some(plan) => Some(
                self.depth_of(plan, e, row, index)
                    .map_err(|m| err(m, &e.data_file))?,
            ),
        };
        let instruction = self
            .meta
            .tasks
            .get(&row.task_index)
            .cloned()
            .ok_or_else(|| {
                err(
                    format!(
                        "task_index {} is not in the dataset's tasks",
                        row.task_index
                    ),
                    &self.info.path,
                )
            })?;
        let (actions, action_valid) = match self.has_action {
            None => (None, None),
            Some(d) => {
                let (a, v) = self.action_chunk(&id, e, j, d, data, &err)?;
                (Some(a), Some(v))
            }
        };
        Ok(Frame {
            index: pos,
            line: 0,
            id,
            camera: cam.key.clone(),
            image,
            image_at,
            depth_at: depth.as_ref().map_or(DepthAt::File, |d| d.at.clone()),
            depth: depth.map(|d| d.file),
            width: cam.width,
            height: cam.height,
            k,
            cam_from_robot,
            depth_scale: crate::input::DEFAULT_DEPTH_SCALE,
            episode: Some(super::episode_name(e.index)),
            instruction: Some(instruction),
            actions,
            action_valid,
            state: row.state.clone(),
            lerobot: Some(LeRobotRow {
                index: index as i64,
                episode_index: row.episode_index,
                frame_index: row.frame_index,
                timestamp: row.timestamp,
                task_index: row.task_index,
            }),
        })
    }

    /// Where a row's image is: its time in the episode's span of the camera's video (which it
    /// must fall inside, else it shows another episode), or the row's image column.
    fn pixels_of(
        &self,
        e: &Episode,
        cam: &CameraPlan,
        row: &RowData,
        index: u64,
    ) -> std::result::Result<(std::path::PathBuf, ImageAt), String> {
        let Some(v) = e.videos.get(&cam.key) else {
            return Ok((
                e.data_file.clone(),
                ImageAt::ParquetRow {
                    column: cam.key.clone(),
                    index,
                },
            ));
        };
        // Its last frame starts a frame before the span's end.
        let (t, span) = (
            f64::from(row.timestamp),
            v.to_timestamp_s - v.from_timestamp_s,
        );
        if !(t > -TOLERANCE_S && t < span - 0.5 / self.info.fps) {
            return Err(format!(
                "timestamp {t} s (row index {index}) is outside the episode's {span:.4} s span of its `{}` video",
                cam.key
            ));
        }
        Ok((v.file.clone(), ImageAt::VideoTime(v.from_timestamp_s + t)))
    }

    /// The `--chunk` actions of episode `e` from its frame `j` on (the last one repeated past
    /// the episode's end) and which positions are real. The chunk's memory is reserved
    /// fallibly: a `--chunk` too large for the address space is [`Error::OutOfMemory`].
    fn action_chunk(
        &self,
        id: &str,
        e: &Episode,
        j: u64,
        dims: usize,
        data: &HashMap<u64, RowData>,
        err: &dyn Fn(String, &Path) -> Error,
    ) -> Result<(Actions, Vec<bool>)> {
        let t = self.opts.chunk;
        let oom = |bytes: usize| Error::OutOfMemory {
            what: format!("frame {id}'s --chunk {t} actions ({t} × {dims} float32)"),
            bytes: bytes as u64,
        };
        let n = t.checked_mul(dims).ok_or_else(|| oom(usize::MAX))?;
        let (mut values, mut valid) = (Vec::new(), Vec::new());
        values
            .try_reserve_exact(n)
            .map_err(|_| oom(n.saturating_mul(4)))?;
        valid.try_reserve_exact(t).map_err(|_| oom(t))?;
        for step in 0..t as u64 {
            let index = e.from_index + (j + step).min(e.length - 1);
            let r = data
                .get(&index)
                .ok_or_else(|| err(format!("no data row with index {index}"), &e.data_file))?;
            match &r.action {
                Some(a) if a.len() == dims => values.extend_from_slice(a),
                _ => {
                    return Err(err(
                        format!("row index {index} has no {dims}-number `action`"),
                        &e.data_file,
                    ));
                }
            }
            valid.push(j + step < e.length);
        }
        Ok((
            Actions {
                steps: t,
                dims,
                data: values,
            },
            valid,
        ))
    }
}
