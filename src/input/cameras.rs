//! `cameras.json`: viewbank's camera table (K, extrinsics, depth scale per camera), read by
//! the directory format and by LeRobot's `--calibration` (docs/FORMAT.md), with the JSON key
//! checks both share (unknown and repeated keys, the line a key is on).

use super::frame::{Camera, DEFAULT_DEPTH_SCALE};
use crate::camera::Intrinsics;
use crate::error::{Error, Result};
use crate::transform::{parse_pose, rigid_inverse};
use nalgebra::Matrix4;
use serde_json::{Map, Value};
use std::collections::{BTreeMap, HashSet};
use std::path::Path;

const CAMERA_KEYS: &[&str] = &[
    "width",
    "height",
    "K",
    "robot_from_cam",
    "cam_from_robot",
    "depth_scale",
];

/// A camera table given by `--calibration` (LeRobot and RLDS inputs): its cameras and its bytes
/// (which the dataset digest covers); empty when none is given.
pub fn read_camera_table(path: Option<&Path>) -> Result<(BTreeMap<String, Camera>, Vec<u8>)> {
    match path {
        None => Ok((BTreeMap::new(), Vec::new())),
        Some(p) => {
            let bytes = std::fs::read(p).map_err(|e| Error::io("reading calibration", p, e))?;
            Ok((parse_cameras(&bytes, p, false)?, bytes))
        }
    }
}

/// Parses a camera table (`path` names it in errors). `strict`: unknown keys are an error
/// (`--strict-manifest`), else they are ignored.
pub fn parse_cameras(bytes: &[u8], path: &Path, strict: bool) -> Result<BTreeMap<String, Camera>> {
    // A UTF-8 byte-order mark (as some editors write) is not part of the JSON.
    let bytes = bytes.strip_prefix(b"\xef\xbb\xbf").unwrap_or(bytes);
    let value: Value = serde_json::from_slice(bytes).map_err(|e| Error::Dataset {
        msg: format!(
            "invalid JSON in cameras table (line {}, column {}: {e})",
            e.line(),
            e.column()
        ),
        path: path.to_path_buf(),
    })?;
    let obj = value.as_object().ok_or_else(|| Error::Dataset {
        msg: "cameras table must be a JSON object keyed by camera name".into(),
        path: path.to_path_buf(),
    })?;
    if obj.is_empty() {
        return Err(Error::Dataset {
            msg: "cameras table is empty".into(),
            path: path.to_path_buf(),
        });
    }
    if strict && let Some((key, line)) = std::str::from_utf8(bytes).ok().and_then(repeated_key) {
        return Err(Error::Dataset {
            msg: format!("line {line}: camera `{key}` is defined twice (--strict-manifest)"),
            path: path.to_path_buf(),
        });
    }
    // serde_json's `Value` keeps no positions: find each camera's line for error messages.
    let key_lines = std::str::from_utf8(bytes)
        .map(top_level_key_lines)
        .unwrap_or_default();
    let mut cameras = BTreeMap::new();
    for (name, v) in obj {
        let line = key_lines.get(name).copied();
        let err = |msg: String| Error::Camera {
            camera: name.clone(),
            msg: match line {
                Some(l) => format!("line {l}: {msg}"),
                None => msg,
            },
            path: path.to_path_buf(),
        };
        let m = v
            .as_object()
            .ok_or_else(|| err("expected an object".into()))?;
        if strict {
            check_keys(m, CAMERA_KEYS).map_err(err)?;
        }
        let dim = |key: &str| -> std::result::Result<u32, String> {
            m.get(key)
                .and_then(Value::as_u64)
                .filter(|&x| x > 0 && x <= 65_535)
                .map(|x| x as u32)
                .ok_or_else(|| format!("`{key}` must be an integer in 1..=65535 (pixels)"))
        };
        let width = dim("width").map_err(err)?;
        let height = dim("height").map_err(err)?;
        let k = Intrinsics::from_json(m.get("K").ok_or_else(|| err("missing `K`".into()))?)
            .map_err(err)?;
        let cam_from_robot = pose_from(m).map_err(err)?.ok_or_else(|| {
            err(
                "exactly one of `robot_from_cam` or `cam_from_robot` is required, found neither"
                    .into(),
            )
        })?;
        let depth_scale = match m.get("depth_scale") {
            None => DEFAULT_DEPTH_SCALE,
            Some(v) => v
                .as_f64()
                .filter(|x| x.is_finite() && *x > 0.0)
                .ok_or_else(|| {
                    err(format!(
                        "`depth_scale` must be a positive number (metres per depth unit), found {v}"
                    ))
                })?,
        };
        cameras.insert(
            name.clone(),
            Camera {
                name: name.clone(),
                width,
                height,
                k,
                cam_from_robot,
                depth_scale,
            },
        );
    }
    Ok(cameras)
}

/// The 1-based line of each key of the top-level JSON object in `text` (the last occurrence
/// when a key repeats, as serde_json keeps the last value). Assumes `text` is valid JSON.
fn top_level_key_lines(text: &str) -> BTreeMap<String, usize> {
    top_level_keys(text).into_iter().collect()
}

/// Every key of the top-level JSON object in `text` with its 1-based line, in order (a
/// repeated key appears each time). Assumes `text` is valid JSON.
fn top_level_keys(text: &str) -> Vec<(String, usize)> {
    let bytes = text.as_bytes();
    let mut keys = Vec::new();
    let (mut depth, mut line, mut i) = (0usize, 1usize, 0usize);
    while i < bytes.len() {
        match bytes[i] {
            b'\n' => line += 1,
            b'{' | b'[' => depth += 1,
            b'}' | b']' => depth = depth.saturating_sub(1),
            b'"' => {
                let start = i;
                i += 1;
                while i < bytes.len() && bytes[i] != b'"' {
                    i += if bytes[i] == b'\\' { 2 } else { 1 };
                }
                if i < bytes.len()
                    && depth == 1
                    && text[i + 1..].trim_start().starts_with(':')
                    && let Ok(key) = serde_json::from_str::<String>(&text[start..=i])
                {
                    keys.push((key, line));
                }
            }
            _ => {}
        }
        i += 1;
    }
    keys
}

/// The first top-level key that `text` (a JSON object) repeats, with its line: JSON parsers
/// keep the last value silently, so `--strict-manifest` refuses it.
pub(crate) fn repeated_key(text: &str) -> Option<(String, usize)> {
    let mut seen = HashSet::new();
    top_level_keys(text)
        .into_iter()
        .find(|(k, _)| !seen.insert(k.clone()))
}

pub(crate) fn check_keys(
    m: &Map<String, Value>,
    allowed: &[&str],
) -> std::result::Result<(), String> {
    let mut unknown: Vec<&String> = m
        .keys()
        .filter(|k| !allowed.contains(&k.as_str()))
        .collect();
    unknown.sort();
    match unknown.first() {
        None => Ok(()),
        Some(k) => Err(format!(
            "unknown key `{k}` (--strict-manifest; allowed: {})",
            allowed.join(", ")
        )),
    }
}

/// `cam_from_robot` from exactly one of the two pose keys, `None` when neither is present.
pub(crate) fn pose_from(
    m: &Map<String, Value>,
) -> std::result::Result<Option<Matrix4<f64>>, String> {
    match (m.get("robot_from_cam"), m.get("cam_from_robot")) {
        (Some(_), Some(_)) => {
            Err("exactly one of `robot_from_cam` or `cam_from_robot` is allowed, found both".into())
        }
        (Some(v), None) => parse_pose(v)
            .map(|robot_from_cam| Some(rigid_inverse(&robot_from_cam)))
            .map_err(|e| format!("robot_from_cam: {e}")),
        (None, Some(v)) => parse_pose(v)
            .map(Some)
            .map_err(|e| format!("cam_from_robot: {e}")),
        (None, None) => Ok(None),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_the_lines_of_top_level_keys() {
        let text = "{\n  \"front\": {\"K\": [1, {\"a\": 2}],\n \"x\": \"}\"},\n\n  \"s\\\"ide\"\n  : {\"front\": 1}\n}";
        let lines = top_level_key_lines(text);
        assert_eq!(lines.len(), 2, "{lines:?}");
        assert_eq!(lines["front"], 2);
        assert_eq!(lines["s\"ide"], 5);
        assert_eq!(repeated_key(text), None);
        assert_eq!(
            repeated_key("{\"id\": \"a\", \"x\": {\"id\": 1}, \"id\": \"b\"}"),
            Some(("id".to_string(), 1))
        );
    }
}
