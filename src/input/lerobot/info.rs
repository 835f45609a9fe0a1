//! `meta/info.json` of a LeRobot dataset: version, fps, features and the path templates.

use crate::error::{Error, Result};
use crate::input::depth_codes::DepthQuantization;
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The LeRobot dataset layouts viewbank reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Version {
    /// `v2.1`: one parquet and one mp4 per episode, `meta/episodes.jsonl`, `meta/tasks.jsonl`.
    V21,
    /// `v3.0`: many episodes per file, `meta/episodes/*/*.parquet`, `meta/tasks.parquet`.
    V30,
}

impl Version {
    /// The `codebase_version` string.
    pub fn name(self) -> &'static str {
        match self {
            Version::V21 => "v2.1",
            Version::V30 => "v3.0",
        }
    }
}

/// One entry of `features`.
#[derive(Clone, Debug, PartialEq)]
pub struct Feature {
    /// `dtype`: `video`, `image`, `float32`, `int64`, ...
    pub dtype: String,
    /// `shape`.
    pub shape: Vec<usize>,
    /// `names` when it is a flat list of strings (e.g. `["height", "width", "channels"]`).
    pub names: Option<Vec<String>>,
    /// What its `info` says of a depth map (lerobot 0.6, `info.is_depth_map`); `None` for
    /// every other feature.
    pub depth: Option<DepthInfo>,
}

/// A depth feature's `info` (lerobot 0.6).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DepthInfo {
    /// A video's code-to-metres map (`video.depth_min`, `video.depth_max`, `video.shift`,
    /// `video.use_log`; each absent one takes lerobot's default).
    pub quantization: DepthQuantization,
    /// `depth_unit` in metres per stored unit: "mm" 0.001, "m" 1 (`None` when absent).
    pub unit_m: Option<f64>,
}

impl Feature {
    /// Whether the feature is a camera (`video` or `image`), not a depth map.
    pub fn is_visual(&self) -> bool {
        (self.dtype == "video" || self.dtype == "image") && self.depth.is_none()
    }

    /// Whether the feature is a depth map (`video` or `image` whose `info.is_depth_map` is
    /// true).
    pub fn is_depth(&self) -> bool {
        (self.dtype == "video" || self.dtype == "image") && self.depth.is_some()
    }

    /// `(width, height)` of a visual feature, from its shape and names (HWC unless the names
    /// say CHW).
    pub fn image_size(&self) -> Option<(u32, u32)> {
        if self.shape.len() != 3 {
            return None;
        }
        let pos = |n: &str| {
            self.names
                .as_ref()
                .and_then(|v| v.iter().position(|x| x == n))
        };
        let (h, w) = match (pos("height"), pos("width")) {
            (Some(h), Some(w)) => (self.shape[h], self.shape[w]),
            _ => (self.shape[0], self.shape[1]),
        };
        Some((u32::try_from(w).ok()?, u32::try_from(h).ok()?))
    }

    /// Elements per row (the product of the shape).
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    /// Whether the shape has no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The parsed `meta/info.json`.
#[derive(Clone, Debug)]
pub struct Info {
    /// The file it came from.
    pub path: PathBuf,
    /// Layout version.
    pub version: Version,
    /// Frames per second of the recording.
    pub fps: f64,
    /// Features by key.
    pub features: BTreeMap<String, Feature>,
    /// `data_path` template.
    pub data_path: String,
    /// `video_path` template (absent when the dataset has no video feature).
    pub video_path: Option<String>,
    /// `chunks_size`: episodes (v2.1) or files (v3.0) per chunk directory.
    pub chunks_size: u64,
    /// `total_episodes`.
    pub total_episodes: u64,
    /// The raw bytes (part of the dataset digest).
    pub bytes: Vec<u8>,
}

impl Info {
    /// Reads `root/meta/info.json`.
    pub fn read(root: &Path) -> Result<Info> {
        let path = root.join("meta").join("info.json");
        let bytes = crate::input::confine::read_regular(&path)?;
        let bad = |msg: String| Error::Dataset {
            msg: format!("LeRobot info: {msg}"),
            path: path.clone(),
        };
        let text = bytes.strip_prefix(b"\xef\xbb\xbf").unwrap_or(&bytes);
        let v: Value = serde_json::from_slice(text).map_err(|e| {
            bad(format!(
                "invalid JSON (line {}, column {}: {e})",
                e.line(),
                e.column()
            ))
        })?;
        let version = match v.get("codebase_version") {
            Some(Value::String(s)) if s == "v3.0" => Version::V30,
            Some(Value::String(s)) if s == "v2.1" => Version::V21,
            Some(Value::String(other)) => {
                return Err(bad(format!(
                    "codebase_version `{other}` is not supported (viewbank reads v2.1 and v3.0; convert older datasets with lerobot's converters)"
                )));
            }
            Some(other) => {
                return Err(bad(format!(
                    "`codebase_version` must be a string like \"v3.0\" or \"v2.1\", found {}",
                    short_json(other)
                )));
            }
            None => return Err(bad("no `codebase_version`".into())),
        };
        let fps = v
            .get("fps")
            .and_then(Value::as_f64)
            .filter(|f| f.is_finite() && *f > 0.0)
            .ok_or_else(|| bad("`fps` must be a positive number".into()))?;
        let text_of = |k: &str| v.get(k).and_then(Value::as_str).map(str::to_string);
        let data_path = text_of("data_path").ok_or_else(|| bad("no `data_path`".into()))?;
        let features = v
            .get("features")
            .and_then(Value::as_object)
            .ok_or_else(|| bad("no `features` object".into()))?
            .iter()
            .map(|(k, f)| {
                parse_feature(f)
                    .map(|f| (k.clone(), f))
                    .map_err(|m| bad(format!("feature `{k}`: {m}")))
            })
            .collect::<Result<BTreeMap<_, _>>>()?;
        Ok(Info {
            version,
            fps,
            features,
            data_path,
            video_path: text_of("video_path"),
            chunks_size: v
                .get("chunks_size")
                .and_then(Value::as_u64)
                .unwrap_or(1000)
                .max(1),
            total_episodes: v.get("total_episodes").and_then(Value::as_u64).unwrap_or(0),
            bytes,
            path,
        })
    }

    /// The feature `key`, or an error listing what the dataset has of the wanted kind.
    pub fn feature(
        &self,
        key: &str,
        what: &str,
        ok: impl Fn(&Feature) -> bool,
    ) -> Result<&Feature> {
        match self.features.get(key) {
            Some(f) if ok(f) => Ok(f),
            found => {
                let have: Vec<&str> = self
                    .features
                    .iter()
                    .filter(|(_, f)| ok(f))
                    .map(|(k, _)| k.as_str())
                    .collect();
                Err(Error::Dataset {
                    msg: format!(
                        "`{key}` {} (expected {what}); the dataset's {what} features: {}",
                        match found {
                            Some(f) if f.is_depth() => format!(
                                "is a `{}` depth feature (info.is_depth_map) of shape {:?}",
                                f.dtype, f.shape
                            ),
                            Some(f) => format!("is a `{}` feature of shape {:?}", f.dtype, f.shape),
                            None => "is not a feature of this dataset".into(),
                        },
                        if have.is_empty() {
                            "none".to_string()
                        } else {
                            have.join(", ")
                        }
                    ),
                    path: self.path.clone(),
                })
            }
        }
    }
}

/// A JSON value for a message, cut to 40 characters.
fn short_json(v: &Value) -> String {
    let text = v.to_string();
    match text.char_indices().nth(40) {
        Some((at, _)) => format!("{}…", &text[..at]),
        None => text,
    }
}

fn parse_feature(v: &Value) -> std::result::Result<Feature, String> {
    let dtype = v
        .get("dtype")
        .and_then(Value::as_str)
        .ok_or("no `dtype`")?
        .to_string();
    let shape = v
        .get("shape")
        .and_then(Value::as_array)
        .ok_or("no `shape`")?
        .iter()
        .map(|d| {
            d.as_u64()
                .map(|d| d as usize)
                .ok_or("`shape` must hold integers")
        })
        .collect::<std::result::Result<Vec<_>, _>>()?;
    let names = v.get("names").and_then(Value::as_array).and_then(|a| {
        a.iter()
            .map(|n| n.as_str().map(str::to_string))
            .collect::<Option<Vec<_>>>()
    });
    Ok(Feature {
        dtype,
        shape,
        names,
        depth: parse_depth_info(v)?,
    })
}

/// The depth part of a feature's `info` (or the legacy `video_info`): `None` unless
/// `is_depth_map` (or `video.is_depth_map`) is true, as lerobot's `depth_keys` decides.
fn parse_depth_info(v: &Value) -> std::result::Result<Option<DepthInfo>, String> {
    let info = v.get("info").and_then(Value::as_object);
    let legacy = v.get("video_info").and_then(Value::as_object);
    let flag = |o: Option<&serde_json::Map<String, Value>>, k: &str| {
        o.and_then(|o| o.get(k)).and_then(Value::as_bool) == Some(true)
    };
    if !(flag(info, "is_depth_map")
        || flag(info, "video.is_depth_map")
        || flag(legacy, "video.is_depth_map"))
    {
        return Ok(None);
    }
    let get = |k: &str| info.and_then(|o| o.get(k)).filter(|x| !x.is_null());
    let d = DepthQuantization::default();
    let number = |k: &str, default: f64| match get(k) {
        None => Ok(default),
        Some(x) => x
            .as_f64()
            .ok_or_else(|| format!("info `{k}` must be a number (metres), found {x}")),
    };
    let quantization = DepthQuantization {
        depth_min_m: number("video.depth_min", d.depth_min_m)?,
        depth_max_m: number("video.depth_max", d.depth_max_m)?,
        shift_m: number("video.shift", d.shift_m)?,
        use_log: match get("video.use_log") {
            None => d.use_log,
            Some(x) => x
                .as_bool()
                .ok_or_else(|| format!("info `video.use_log` must be true or false, found {x}"))?,
        },
    };
    quantization
        .validate()
        .map_err(|m| format!("depth quantization: {m}"))?;
    let unit_m = match get("depth_unit") {
        None => None,
        Some(Value::String(u)) if u == "mm" => Some(0.001),
        Some(Value::String(u)) if u == "m" => Some(1.0),
        Some(x) => {
            return Err(format!(
                "info `depth_unit` must be \"mm\" or \"m\", found {x}"
            ));
        }
    };
    Ok(Some(DepthInfo {
        quantization,
        unit_m,
    }))
}

/// Fills a Python format template such as `data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet`
/// (`{name}` and `{name:0Nd}` only).
pub fn fill_template(
    template: &str,
    values: &[(&str, &str)],
    ints: &[(&str, u64)],
) -> std::result::Result<String, String> {
    let mut out = String::new();
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let close = rest[open..]
            .find('}')
            .map(|c| open + c)
            .ok_or_else(|| format!("unclosed `{{` in path template `{template}`"))?;
        let field = &rest[open + 1..close];
        let (name, spec) = field.split_once(':').unwrap_or((field, ""));
        if let Some((_, s)) = values.iter().find(|(n, _)| *n == name) {
            out.push_str(s);
        } else if let Some((_, x)) = ints.iter().find(|(n, _)| *n == name) {
            let width = spec
                .strip_prefix('0')
                .and_then(|s| s.strip_suffix('d'))
                .and_then(|s| s.parse::<usize>().ok());
            match (spec, width) {
                ("", _) | ("d", _) => out.push_str(&x.to_string()),
                (_, Some(w)) => out.push_str(&format!("{x:0w$}")),
                _ => {
                    return Err(format!(
                        "unsupported format `{{{field}}}` in path template `{template}`"
                    ));
                }
            }
        } else {
            return Err(format!(
                "unknown field `{name}` in path template `{template}`"
            ));
        }
        rest = &rest[close + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn templates_fill_like_python() {
        let t = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";
        assert_eq!(
            fill_template(
                t,
                &[("video_key", "observation.images.front")],
                &[("chunk_index", 0), ("file_index", 12)]
            ),
            Ok("videos/observation.images.front/chunk-000/file-012.mp4".into())
        );
        let t = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet";
        assert_eq!(
            fill_template(t, &[], &[("episode_chunk", 1), ("episode_index", 1234)]),
            Ok("data/chunk-001/episode_001234.parquet".into())
        );
        assert!(fill_template("{nope}", &[], &[]).is_err());
        assert!(fill_template("{a:x}", &[], &[("a", 1)]).is_err());
        assert!(fill_template("{a", &[], &[("a", 1)]).is_err());
    }

    #[test]
    fn image_size_follows_the_names() {
        let f = Feature {
            dtype: "video".into(),
            shape: vec![3, 48, 64],
            names: Some(vec!["channels".into(), "height".into(), "width".into()]),
            depth: None,
        };
        assert_eq!(f.image_size(), Some((64, 48)));
        let f = Feature {
            names: None,
            shape: vec![48, 64, 3],
            ..f
        };
        assert_eq!(f.image_size(), Some((64, 48)));
    }
}
