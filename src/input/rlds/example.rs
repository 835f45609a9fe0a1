//! `tf.train.Example` (tensorflow/core/example/{example,feature}.proto) as `prost` messages
//! written by hand — no protoc, no build script — and its features as the lists RLDS readers
//! need. `repeated float` / `repeated int64` decode packed or not, as protobuf requires. The
//! features map is a `BTreeMap`, so an encoded Example has its keys in sorted order: the
//! export writes the same bytes every time.

use prost::Message;
use std::collections::BTreeMap;

/// `message BytesList { repeated bytes value = 1; }`
#[derive(Clone, PartialEq, Message)]
pub struct BytesList {
    /// The values.
    #[prost(bytes = "vec", repeated, tag = "1")]
    pub value: Vec<Vec<u8>>,
}

/// `message FloatList { repeated float value = 1 [packed = true]; }`
#[derive(Clone, PartialEq, Message)]
pub struct FloatList {
    /// The values.
    #[prost(float, repeated, tag = "1")]
    pub value: Vec<f32>,
}

/// `message Int64List { repeated int64 value = 1 [packed = true]; }`
#[derive(Clone, PartialEq, Message)]
pub struct Int64List {
    /// The values.
    #[prost(int64, repeated, tag = "1")]
    pub value: Vec<i64>,
}

/// `oneof kind` of `Feature`.
#[derive(Clone, PartialEq, prost::Oneof)]
pub enum Kind {
    /// `BytesList bytes_list = 1;`
    #[prost(message, tag = "1")]
    BytesList(BytesList),
    /// `FloatList float_list = 2;`
    #[prost(message, tag = "2")]
    FloatList(FloatList),
    /// `Int64List int64_list = 3;`
    #[prost(message, tag = "3")]
    Int64List(Int64List),
}

/// `message Feature { oneof kind { ... } }`
#[derive(Clone, PartialEq, Message)]
pub struct Feature {
    /// The list (`None`: an empty feature).
    #[prost(oneof = "Kind", tags = "1, 2, 3")]
    pub kind: Option<Kind>,
}

/// `message Features { map<string, Feature> feature = 1; }`
#[derive(Clone, PartialEq, Message)]
pub struct Features {
    /// Features by key.
    #[prost(btree_map = "string, message", tag = "1")]
    pub feature: BTreeMap<String, Feature>,
}

/// `message Example { Features features = 1; }`
#[derive(Clone, PartialEq, Message)]
pub struct Example {
    /// The features.
    #[prost(message, optional, tag = "1")]
    pub features: Option<Features>,
}

/// A decoded Example's features by key.
pub fn decode(bytes: &[u8]) -> Result<BTreeMap<String, Feature>, String> {
    let ex = Example::decode(bytes).map_err(|e| format!("not a tf.train.Example: {e}"))?;
    Ok(ex.features.map(|f| f.feature).unwrap_or_default())
}

/// `features` encoded as a `tf.train.Example` (keys in sorted order).
pub fn encode(features: BTreeMap<String, Feature>) -> Vec<u8> {
    Example {
        features: Some(Features { feature: features }),
    }
    .encode_to_vec()
}

impl Feature {
    /// A `bytes_list` feature.
    pub fn from_bytes(value: Vec<Vec<u8>>) -> Feature {
        Feature {
            kind: Some(Kind::BytesList(BytesList { value })),
        }
    }

    /// A `float_list` feature.
    pub fn from_floats(value: Vec<f32>) -> Feature {
        Feature {
            kind: Some(Kind::FloatList(FloatList { value })),
        }
    }

    /// An `int64_list` feature.
    pub fn from_ints(value: Vec<i64>) -> Feature {
        Feature {
            kind: Some(Kind::Int64List(Int64List { value })),
        }
    }

    /// The list's kind in messages.
    pub fn kind_name(&self) -> &'static str {
        match &self.kind {
            None => "an empty feature",
            Some(Kind::BytesList(_)) => "a bytes_list",
            Some(Kind::FloatList(_)) => "a float_list",
            Some(Kind::Int64List(_)) => "an int64_list",
        }
    }

    /// Its values in a list of the kind `kind_name` says, or the number of values.
    pub fn len(&self) -> usize {
        match &self.kind {
            None => 0,
            Some(Kind::BytesList(l)) => l.value.len(),
            Some(Kind::FloatList(l)) => l.value.len(),
            Some(Kind::Int64List(l)) => l.value.len(),
        }
    }

    /// Whether it holds no value.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Its values as numbers (float or int64 lists; an empty feature is an empty list).
    pub fn numbers(&self) -> Option<Vec<f64>> {
        match &self.kind {
            None => Some(Vec::new()),
            Some(Kind::FloatList(l)) => Some(l.value.iter().map(|&x| f64::from(x)).collect()),
            Some(Kind::Int64List(l)) => Some(l.value.iter().map(|&x| x as f64).collect()),
            Some(Kind::BytesList(_)) => None,
        }
    }

    /// Its values as byte strings (bytes lists; an empty feature is an empty list).
    pub fn bytes(&self) -> Option<&[Vec<u8>]> {
        match &self.kind {
            None => Some(&[]),
            Some(Kind::BytesList(l)) => Some(&l.value),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `tf.train.Example(features=tf.train.Features(feature={"a": float_list [1.5, -2],
    /// "b": bytes_list [b"hi"], "c": int64_list [3, -1]}))`, serialized by hand from the wire
    /// format (tags 1/2/3, packed numbers), as TensorFlow writes it.
    fn example_bytes() -> Vec<u8> {
        fn entry(key: &str, feature: &[u8]) -> Vec<u8> {
            let mut e = vec![0x0a, key.len() as u8];
            e.extend_from_slice(key.as_bytes());
            e.push(0x12);
            e.push(feature.len() as u8);
            e.extend_from_slice(feature);
            let mut out = vec![0x0a, e.len() as u8];
            out.extend(e);
            out
        }
        let mut floats = vec![0x12, 10, 0x0a, 8];
        floats.extend(1.5f32.to_le_bytes());
        floats.extend((-2f32).to_le_bytes());
        let bytes = [0x0a, 4, 0x0a, 2, b'h', b'i'];
        // int64 -1 is ten bytes of varint.
        let mut ints = vec![0x1a, 13, 0x0a, 11, 3];
        ints.extend([0xff; 9]);
        ints.push(0x01);
        let mut features = entry("a", &floats);
        features.extend(entry("b", &bytes));
        features.extend(entry("c", &ints));
        let mut out = vec![0x0a, features.len() as u8];
        out.extend(features);
        out
    }

    #[test]
    fn decodes_tensorflow_wire_format() {
        let f = decode(&example_bytes()).unwrap();
        assert_eq!(f["a"].numbers().unwrap(), [1.5, -2.0]);
        assert_eq!(f["b"].bytes().unwrap(), [b"hi".to_vec()]);
        assert_eq!(f["c"].numbers().unwrap(), [3.0, -1.0]);
        assert_eq!(f["a"].kind_name(), "a float_list");
        assert!(f["a"].bytes().is_none() && f["b"].numbers().is_none());
        // And prost's own encoding decodes the same.
        let again = Example {
            features: Some(Features { feature: f.clone() }),
        }
        .encode_to_vec();
        assert_eq!(decode(&again).unwrap(), f);
    }

    #[test]
    fn garbage_is_refused_without_panic() {
        assert!(
            decode(b"\xff\xff\xff")
                .unwrap_err()
                .contains("not a tf.train.Example")
        );
        // A length field far past the end.
        assert!(decode(&[0x0a, 0xff, 0xff, 0xff, 0x7f]).is_err());
        let mut cut = example_bytes();
        cut.truncate(cut.len() - 3);
        assert!(decode(&cut).is_err());
    }
}
