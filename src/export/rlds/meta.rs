//! The metadata of an RLDS export: `features.json` (the TFDS feature tree, as
//! `tfds.features.FeaturesDict.to_json()` writes it) and `dataset_info.json` (the split's
//! shards and their episode counts), both read back by `tfds.builder_from_directory` and by
//! viewbank's own RLDS reader (`src/input/rlds/features.rs`).

use serde_json::{Map, Value, json};

const CLASS: &str = "tensorflow_datasets.core.features.";

/// A leaf of the feature tree.
#[derive(Clone, Debug, PartialEq)]
pub enum Leaf {
    /// `Image(shape, encoding_format="png")`, uint8.
    Png {
        height: u32,
        width: u32,
        channels: u32,
    },
    /// `Tensor(shape, dtype)`.
    Tensor {
        shape: Vec<usize>,
        dtype: &'static str,
    },
    /// `Scalar(dtype)`.
    Scalar { dtype: &'static str },
    /// `Text()`.
    Text,
}

impl Leaf {
    fn json(&self) -> Value {
        let dims = |d: &[usize]| json!({"dimensions": d.iter().map(|x| x.to_string()).collect::<Vec<_>>()});
        match self {
            Leaf::Png {
                height,
                width,
                channels,
            } => json!({
                "image": {"dtype": "uint8", "encodingFormat": "png",
                    "shape": dims(&[*height as usize, *width as usize, *channels as usize])},
                "pythonClassName": format!("{CLASS}image_feature.Image"),
            }),
            Leaf::Tensor { shape, dtype } => json!({
                "pythonClassName": format!("{CLASS}tensor_feature.Tensor"),
                "tensor": {"dtype": dtype, "encoding": "none", "shape": dims(shape)},
            }),
            Leaf::Scalar { dtype } => json!({
                "pythonClassName": format!("{CLASS}scalar.Scalar"),
                "tensor": {"dtype": dtype, "encoding": "none", "shape": {}},
            }),
            Leaf::Text => json!({
                "pythonClassName": format!("{CLASS}text_feature.Text"),
                "text": {},
            }),
        }
    }
}

/// Leaves by their `/`-separated path (under `steps/` or `episode_metadata/`).
pub type Leaves = Vec<(String, Leaf)>;

/// Inserts `leaf` at the `/`-separated `path` of a tree of feature dicts (plain maps here).
fn insert(tree: &mut Map<String, Value>, path: &str, leaf: Value) {
    match path.split_once('/') {
        None => {
            tree.insert(path.to_string(), leaf);
        }
        Some((head, rest)) => {
            let child = tree
                .entry(head.to_string())
                .or_insert_with(|| Value::Object(Map::new()));
            if let Value::Object(m) = child {
                insert(m, rest, leaf);
            }
        }
    }
}

/// A tree of plain maps as TFDS `FeaturesDict`s.
fn features_dict(tree: Map<String, Value>) -> Value {
    let features: Map<String, Value> = tree
        .into_iter()
        .map(|(k, v)| {
            let is_leaf = v.get("pythonClassName").is_some();
            match v {
                Value::Object(m) if !is_leaf => (k, features_dict(m)),
                other => (k, other),
            }
        })
        .collect();
    json!({
        "featuresDict": {"features": features},
        "pythonClassName": format!("{CLASS}features_dict.FeaturesDict"),
    })
}

/// `features.json` of the step features `steps` (keys under `steps/`) and the episode
/// features `episode` (keys under `episode_metadata/`).
pub fn features_json(steps: &[(String, Leaf)], episode: &[(String, Leaf)]) -> Value {
    let mut step_tree = Map::new();
    for (k, l) in steps {
        insert(&mut step_tree, k, l.json());
    }
    let mut episode_tree = Map::new();
    for (k, l) in episode {
        insert(&mut episode_tree, k, l.json());
    }
    let mut top = Map::new();
    top.insert("episode_metadata".into(), features_dict(episode_tree));
    top.insert(
        "steps".into(),
        json!({
            "pythonClassName": format!("{CLASS}dataset_feature.Dataset"),
            "sequence": {"feature": features_dict(step_tree), "length": "-1"},
        }),
    );
    json!({
        "featuresDict": {"features": top},
        "pythonClassName": format!("{CLASS}features_dict.FeaturesDict"),
    })
}

/// `dataset_info.json` of the dataset `name` with one split `train` of these shard lengths.
pub fn dataset_info(name: &str, description: &str, shard_lengths: &[u64], bytes: u64) -> Value {
    json!({
        "description": description,
        "fileFormat": "tfrecord",
        "moduleName": "viewbank",
        "name": name,
        "splits": [{
            "filepathTemplate": "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}",
            "name": "train",
            "numBytes": bytes.to_string(),
            "shardLengths": shard_lengths.iter().map(u64::to_string).collect::<Vec<_>>(),
        }],
        "version": "1.0.0",
    })
}

/// The file name of shard `i` of `n` of the split `train` of `name`.
pub fn shard_name(name: &str, i: usize, n: usize) -> String {
    format!("{name}-train.tfrecord-{i:05}-of-{n:05}")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::input::rlds::features::{Kind, parse};

    #[test]
    fn viewbanks_reader_reads_the_tree_back() {
        let steps = vec![
            (
                "observation/front".to_string(),
                Leaf::Png {
                    height: 72,
                    width: 96,
                    channels: 3,
                },
            ),
            (
                "action".to_string(),
                Leaf::Tensor {
                    shape: vec![8],
                    dtype: "float32",
                },
            ),
            (
                "viewbank/front/cam_from_robot".to_string(),
                Leaf::Tensor {
                    shape: vec![4, 4],
                    dtype: "float32",
                },
            ),
            ("is_first".to_string(), Leaf::Scalar { dtype: "bool" }),
            ("language_instruction".to_string(), Leaf::Text),
        ];
        let episode = vec![("file_path".to_string(), Leaf::Text)];
        let j = features_json(&steps, &episode);
        let f = parse(j.to_string().as_bytes()).unwrap();
        let keys: Vec<&str> = f.keys().map(String::as_str).collect();
        assert_eq!(
            keys,
            [
                "episode_metadata/file_path",
                "steps/action",
                "steps/is_first",
                "steps/language_instruction",
                "steps/observation/front",
                "steps/viewbank/front/cam_from_robot"
            ]
        );
        assert!(f["steps/viewbank/front/cam_from_robot"].per_step);
        assert_eq!(
            f["steps/viewbank/front/cam_from_robot"].numbers_per_item(),
            Some(16)
        );
        assert_eq!(
            f["steps/observation/front"].kind,
            Kind::Image {
                shape: vec![72, 96, 3],
                encoding: "png".into()
            }
        );
        assert!(!f["episode_metadata/file_path"].per_step);
    }

    #[test]
    fn shard_names_follow_the_template() {
        assert_eq!(shard_name("ds", 3, 12), "ds-train.tfrecord-00003-of-00012");
        let info = dataset_info("ds", "d", &[2, 1], 10);
        assert_eq!(info["splits"][0]["shardLengths"], json!(["2", "1"]));
    }
}
