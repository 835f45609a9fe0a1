//! The feature tree of `features.json` (TFDS's `FeaturesDict` serialized as JSON), flattened
//! to the keys of the records: nested dicts join with `/`, and a `Dataset` / `Sequence` (RLDS's
//! `steps`) makes its leaves per-step features, stored in one record as the stacked list.

use serde_json::Value;
use std::collections::BTreeMap;

/// What a leaf feature holds.
#[derive(Clone, Debug, PartialEq)]
pub enum Kind {
    /// An encoded image (`tfds.features.Image`): one byte string per step.
    Image {
        /// `[height, width, channels]` (-1 where unknown).
        shape: Vec<i64>,
        /// `jpeg` or `png` (the decoder reads both).
        encoding: String,
    },
    /// A tensor (`Tensor`, `Scalar`): float (float64 is stored as float32) or integer numbers.
    Tensor {
        /// Its shape (`[]` for a scalar).
        shape: Vec<i64>,
        /// Its dtype as TFDS names it (`float32`, `float64`, `int64`, `bool`, ...).
        dtype: String,
    },
    /// Text (`tfds.features.Text`): one UTF-8 byte string per step.
    Text,
    /// A ragged step feature (`Sequence(Tensor(shape))` inside the steps): a variable number
    /// of `shape` items per step, stored as `KEY/ragged_flat_values` (every step's items,
    /// stacked) and `KEY/ragged_row_lengths_0` (items per step).
    Ragged {
        /// One item's shape.
        shape: Vec<i64>,
        /// Its dtype.
        dtype: String,
    },
    /// A feature kind this reader does not read (ragged tensors, nested sequences, ...).
    Other(String),
}

/// One leaf of the tree.
#[derive(Clone, Debug, PartialEq)]
pub struct Spec {
    /// Its key in the records, e.g. `steps/observation/image`.
    pub key: String,
    /// Whether it is per step (inside the `steps` sequence).
    pub per_step: bool,
    /// What it holds.
    pub kind: Kind,
}

impl Spec {
    /// Numbers per step (per episode for an episode feature) of a tensor of known shape.
    pub fn numbers_per_item(&self) -> Option<usize> {
        match &self.kind {
            Kind::Tensor { shape, .. } => shape.iter().try_fold(1usize, |n, &d| {
                usize::try_from(d).ok().and_then(|d| n.checked_mul(d))
            }),
            _ => None,
        }
    }

    /// Whether it is a float tensor.
    pub fn is_float(&self) -> bool {
        matches!(&self.kind, Kind::Tensor { dtype, .. } if dtype.starts_with("float"))
    }

    /// What it is, for messages.
    pub fn describe(&self) -> String {
        let scope = if self.per_step { "step" } else { "episode" };
        match &self.kind {
            Kind::Image { shape, encoding } => format!("a {scope} image {shape:?} ({encoding})"),
            Kind::Tensor { shape, dtype } => format!("a {scope} {dtype} tensor {shape:?}"),
            Kind::Text => format!("{scope} text"),
            Kind::Ragged { shape, dtype } => {
                format!(
                    "a ragged {scope} {dtype} feature (a variable number of {shape:?} items per step)"
                )
            }
            Kind::Other(c) => format!("a {scope} {c}"),
        }
    }
}

fn dims(v: &Value) -> Vec<i64> {
    v.pointer("/shape/dimensions")
        .and_then(Value::as_array)
        .map(|d| {
            d.iter()
                .map(|x| {
                    x.as_i64()
                        .or_else(|| x.as_str().and_then(|s| s.parse().ok()))
                        .unwrap_or(-1)
                })
                .collect()
        })
        .unwrap_or_default()
}

fn walk(v: &Value, prefix: &str, depth: u32, out: &mut Vec<Spec>) -> Result<(), String> {
    let key = prefix.trim_end_matches('/').to_string();
    let class = v
        .get("pythonClassName")
        .and_then(Value::as_str)
        .unwrap_or("")
        .rsplit('.')
        .next()
        .unwrap_or("")
        .to_string();
    let leaf = |kind| Spec {
        key: key.clone(),
        per_step: depth > 0,
        kind,
    };
    if let Some(d) = v.get("featuresDict") {
        let features = d
            .get("features")
            .and_then(Value::as_object)
            .ok_or_else(|| format!("`{key}`: featuresDict has no `features` object"))?;
        for (name, f) in features {
            walk(f, &format!("{prefix}{name}/"), depth, out)?;
        }
    } else if let Some(s) = v.get("sequence") {
        let inner = s
            .get("feature")
            .ok_or_else(|| format!("`{key}`: sequence has no `feature`"))?;
        let tensor = inner.get("tensor").filter(|t| {
            t.get("encoding")
                .and_then(Value::as_str)
                .is_none_or(|e| e == "none" || e.is_empty())
        });
        let dtype = |t: &Value| {
            t.get("dtype")
                .and_then(Value::as_str)
                .unwrap_or("")
                .to_string()
        };
        if depth == 0 && (class == "Dataset" || key == "steps") {
            // The episode's steps.
            walk(inner, prefix, depth + 1, out)?;
        } else if let Some(t) = tensor {
            if depth > 0 {
                out.push(leaf(Kind::Ragged {
                    shape: dims(t),
                    dtype: dtype(t),
                }));
            } else {
                // An episode's variable-length list: one stacked list.
                let mut shape = vec![-1];
                shape.extend(dims(t));
                out.push(leaf(Kind::Tensor {
                    shape,
                    dtype: dtype(t),
                }));
            }
        } else {
            out.push(leaf(Kind::Other(if depth > 0 {
                "nested sequence".into()
            } else {
                "variable-length sequence".into()
            })));
        }
    } else if let Some(i) = v.get("image") {
        out.push(leaf(Kind::Image {
            shape: dims(i),
            encoding: i
                .get("encodingFormat")
                .and_then(Value::as_str)
                .unwrap_or("png")
                .to_string(),
        }));
    } else if let Some(t) = v.get("tensor") {
        let encoding = t.get("encoding").and_then(Value::as_str).unwrap_or("none");
        out.push(leaf(if encoding == "none" || encoding.is_empty() {
            Kind::Tensor {
                shape: dims(t),
                dtype: t
                    .get("dtype")
                    .and_then(Value::as_str)
                    .unwrap_or("")
                    .to_string(),
            }
        } else {
            Kind::Other(format!("{encoding}-encoded tensor"))
        }));
    } else if v.get("text").is_some() {
        out.push(leaf(Kind::Text));
    } else {
        out.push(leaf(Kind::Other(if class.is_empty() {
            "feature of unknown kind".into()
        } else {
            class
        })));
    }
    Ok(())
}

/// The leaves of a `features.json`, by key.
pub fn parse(bytes: &[u8]) -> Result<BTreeMap<String, Spec>, String> {
    let v: Value = serde_json::from_slice(bytes).map_err(|e| format!("not JSON: {e}"))?;
    let mut out = Vec::new();
    walk(&v, "", 0, &mut out)?;
    Ok(out.into_iter().map(|s| (s.key.clone(), s)).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flattens_steps_and_metadata() {
        let j = serde_json::json!({
          "pythonClassName": "tensorflow_datasets.core.features.features_dict.FeaturesDict",
          "featuresDict": {"features": {
            "steps": {"pythonClassName": "tensorflow_datasets.core.features.dataset_feature.Dataset",
              "sequence": {"feature": {"pythonClassName": "tensorflow_datasets.core.features.features_dict.FeaturesDict",
                "featuresDict": {"features": {
                  "observation": {"featuresDict": {"features": {
                    "image": {"pythonClassName": "tensorflow_datasets.core.features.image_feature.Image",
                      "image": {"shape": {"dimensions": ["72", "96", "3"]}, "dtype": "uint8", "encodingFormat": "jpeg"}}}}},
                  "action": {"pythonClassName": "tensorflow_datasets.core.features.tensor_feature.Tensor",
                    "tensor": {"shape": {"dimensions": ["8"]}, "dtype": "float64", "encoding": "none"}},
                  "is_first": {"pythonClassName": "tensorflow_datasets.core.features.scalar.Scalar",
                    "tensor": {"shape": {}, "dtype": "bool", "encoding": "none"}},
                  "language_instruction": {"pythonClassName": "tensorflow_datasets.core.features.text_feature.Text", "text": {}}}}},
                "length": "-1"}},
            "episode_metadata": {"featuresDict": {"features": {
              "file_path": {"pythonClassName": "tensorflow_datasets.core.features.text_feature.Text", "text": {}}}}}}}
        });
        let f = parse(j.to_string().as_bytes()).unwrap();
        let keys: Vec<&str> = f.keys().map(String::as_str).collect();
        assert_eq!(
            keys,
            [
                "episode_metadata/file_path",
                "steps/action",
                "steps/is_first",
                "steps/language_instruction",
                "steps/observation/image"
            ]
        );
        assert!(f["steps/action"].per_step && !f["episode_metadata/file_path"].per_step);
        assert_eq!(f["steps/action"].numbers_per_item(), Some(8));
        assert_eq!(f["steps/is_first"].numbers_per_item(), Some(1));
        assert_eq!(
            f["steps/observation/image"].kind,
            Kind::Image {
                shape: vec![72, 96, 3],
                encoding: "jpeg".into()
            }
        );
        assert_eq!(f["episode_metadata/file_path"].kind, Kind::Text);
    }
}
