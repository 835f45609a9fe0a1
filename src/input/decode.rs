//! Decoding frames' images wherever they are: image files, video files (one `ffmpeg` per
//! camera, reading forward, never a seek per frame) and PNG bytes inside a data parquet.
//! Used by the pipeline's geometry stage, which asks for frames in manifest order.

use super::parquet::{Table, as_i64, get, image_bytes};
use crate::error::{Error, Result};
use crate::imageio::{Rgb8, decode_rgb_at_most, read_rgb_at_most};
use crate::input::video::VideoDecoder;
use crate::input::{Frame, ImageAt};
use std::collections::HashMap;
use std::path::PathBuf;

/// LeRobot's timestamp tolerance, seconds (a video frame matches a row within it).
pub const TOLERANCE_S: f64 = 1e-4;
/// A later frame more than this far ahead of a decoder's position restarts it with one seek
/// instead of decoding the gap, seconds.
pub const SEEK_GAP_S: f64 = 5.0;
/// A (re)started decoder starts this long before the first time it is asked for, seconds, so
/// that float rounding of `from_timestamp + timestamp` cannot drop the frame.
pub const SEEK_MARGIN_S: f64 = 0.25;

/// Cached rows of one parquet row group's image column.
struct ImageRows {
    file: PathBuf,
    column: String,
    rows: HashMap<u64, Vec<u8>>,
}

/// Decodes frames' images; keeps one video decoder and one image-row cache per camera.
#[derive(Default)]
pub struct FrameDecoder {
    videos: HashMap<String, VideoDecoder>,
    images: HashMap<String, ImageRows>,
}

impl FrameDecoder {
    /// A decoder with nothing open.
    pub fn new() -> Self {
        FrameDecoder::default()
    }

    /// The RGB8 image of `frame`, checked against its camera's size.
    pub fn decode(&mut self, frame: &Frame) -> Result<Rgb8> {
        let fail = |msg: String| Error::Frame {
            frame_id: frame.id.clone(),
            msg,
            path: frame.image.clone(),
        };
        let image = match &frame.image_at {
            ImageAt::File => {
                read_rgb_at_most(&frame.image, frame.width, frame.height).map_err(fail)?
            }
            ImageAt::VideoTime(t) => {
                let rgb = self
                    .video_frame(frame, *t)
                    .map_err(|m| fail(episode_msg(frame, m)))?;
                Rgb8 {
                    width: frame.width,
                    height: frame.height,
                    data: rgb,
                }
            }
            ImageAt::ParquetRow { column, index } => {
                let bytes = self.image_row(frame, column, *index)?;
                decode_rgb_at_most(&bytes, frame.width, frame.height)
                    .map_err(|m| fail(episode_msg(frame, format!("`{column}`: {m}"))))?
            }
        };
        frame.check_size("image", (image.width, image.height), &frame.image)?;
        Ok(image)
    }

    fn video_frame(&mut self, frame: &Frame, time_s: f64) -> std::result::Result<Vec<u8>, String> {
        let reuse = self.videos.get(&frame.camera).is_some_and(|d| {
            d.path() == frame.image
                && d.last_time_s()
                    .is_none_or(|last| time_s > last - TOLERANCE_S && time_s - last < SEEK_GAP_S)
        });
        if !reuse {
            let start = (time_s - SEEK_MARGIN_S).max(0.0);
            let d = VideoDecoder::open(&frame.image, frame.width, frame.height, start)?;
            self.videos.insert(frame.camera.clone(), d);
        }
        let d = self.videos.get_mut(&frame.camera).ok_or("no decoder")?;
        d.frame_at(time_s, TOLERANCE_S)
    }

    fn image_row(&mut self, frame: &Frame, column: &str, index: u64) -> Result<Vec<u8>> {
        let cached = self
            .images
            .get_mut(&frame.camera)
            .filter(|c| c.file == frame.image && c.column == column);
        if let Some(c) = cached
            && let Some(b) = c.rows.remove(&index)
        {
            return Ok(b);
        }
        let t = Table::open(&frame.image)?;
        let mut rows = HashMap::new();
        t.for_each_row(&["index", column], Some(index..index + 1), |row| {
            let i = get(row, "index").and_then(as_i64).and_then(|i| u64::try_from(i).ok());
            match (i, get(row, column).and_then(image_bytes)) {
                (Some(i), Some(b)) if i >= index => {
                    rows.insert(i, b.to_vec());
                }
                (Some(_), Some(_)) => {}
                (i, _) => {
                    return Err(Error::Frame {
                        frame_id: frame.id.clone(),
                        msg: episode_msg(frame, format!(
                            "row index {}: `{column}` holds no image bytes (expected struct<bytes, path>)",
                            i.map_or("?".to_string(), |i| i.to_string())
                        )),
                        path: frame.image.clone(),
                    });
                }
            }
            Ok(true)
        })?;
        let bytes = rows.remove(&index).ok_or_else(|| Error::Frame {
            frame_id: frame.id.clone(),
            msg: episode_msg(frame, format!("no row with index {index} in this file")),
            path: frame.image.clone(),
        })?;
        self.images.insert(
            frame.camera.clone(),
            ImageRows {
                file: frame.image.clone(),
                column: column.to_string(),
                rows,
            },
        );
        Ok(bytes)
    }
}

fn episode_msg(frame: &Frame, msg: String) -> String {
    match &frame.lerobot {
        Some(r) => format!(
            "episode {}, frame {}: {msg}",
            r.episode_index, r.frame_index
        ),
        None => msg,
    }
}
