//! One RLDS episode: a decoded `tf.train.Example` read through the feature tree — its step
//! count, and any feature's values per step (a per-step feature is the stacked list of its
//! steps: `T = length / numbers per step`) or per episode.

use super::example::{self, Feature};
use super::features::{Kind, Spec};
use std::collections::BTreeMap;

/// A decoded episode record.
pub struct Episode {
    features: BTreeMap<String, Feature>,
    /// Steps in the episode.
    pub steps: usize,
}

/// The keys TFDS stores a ragged feature under.
pub fn ragged_keys(key: &str) -> (String, String) {
    (
        format!("{key}/ragged_flat_values"),
        format!("{key}/ragged_row_lengths_0"),
    )
}

/// The step count of the ragged feature `s` (its row lengths), its flat values checked to be
/// as many as the rows say; `None` when the record lacks it.
fn ragged_steps(features: &BTreeMap<String, Feature>, s: &Spec) -> Result<Option<usize>, String> {
    let (flat_key, rows_key) = ragged_keys(&s.key);
    let Some(rows) = features.get(&rows_key) else {
        return Ok(None);
    };
    let lengths = rows.numbers().ok_or_else(|| {
        format!(
            "feature `{rows_key}` is {}, expected int64 row lengths",
            rows.kind_name()
        )
    })?;
    let per = ragged_item(s);
    let mut want = 0usize;
    for &l in &lengths {
        if l < 0.0 || l.fract() != 0.0 {
            return Err(format!("feature `{rows_key}` has a row length {l}"));
        }
        want = want
            .checked_add((l as usize).saturating_mul(per))
            .ok_or_else(|| format!("feature `{rows_key}`: row lengths overflow"))?;
    }
    let have = features.get(&flat_key).map_or(0, Feature::len);
    if have != want {
        return Err(format!(
            "feature `{flat_key}` has {have} values but `{rows_key}` says {want} ({} per item)",
            per
        ));
    }
    Ok(Some(lengths.len()))
}

/// Numbers in one item of a ragged feature (1 for a scalar item).
fn ragged_item(s: &Spec) -> usize {
    match &s.kind {
        Kind::Ragged { shape, .. } => shape
            .iter()
            .map(|&d| usize::try_from(d).unwrap_or(0))
            .product(),
        _ => 0,
    }
}

/// The steps the per-step feature `s` tells in a record (`None`: absent, or a kind that does
/// not tell them).
fn step_count(features: &BTreeMap<String, Feature>, s: &Spec) -> Result<Option<usize>, String> {
    let per = match &s.kind {
        Kind::Ragged { .. } => return ragged_steps(features, s),
        Kind::Image { .. } | Kind::Text => 1,
        Kind::Tensor { .. } => match s.numbers_per_item() {
            Some(0) | None => return Ok(None),
            Some(n) => n,
        },
        Kind::Other(_) => return Ok(None),
    };
    let Some(f) = features.get(&s.key) else {
        return Ok(None);
    };
    if f.len() % per != 0 {
        return Err(format!(
            "feature `{}` has {} values, not a multiple of its {per} per step",
            s.key,
            f.len()
        ));
    }
    Ok(Some(f.len() / per))
}

impl Episode {
    /// A ragged step feature's values: per step, the numbers of that step's items (flattened).
    pub fn ragged(&self, spec: &Spec) -> Result<Vec<Vec<f64>>, String> {
        let (flat_key, rows_key) = ragged_keys(&spec.key);
        let missing = || {
            format!(
                "features.json names `{}` but the record has no `{rows_key}`",
                spec.key
            )
        };
        let rows = self.features.get(&rows_key).ok_or_else(missing)?;
        let lengths = rows.numbers().unwrap_or_default();
        if lengths.len() != self.steps {
            return Err(format!(
                "feature `{rows_key}` has {} rows, expected {} steps",
                lengths.len(),
                self.steps
            ));
        }
        let flat = match self.features.get(&flat_key) {
            Some(f) => f.numbers().ok_or_else(|| {
                format!(
                    "feature `{flat_key}` is {}, expected numbers",
                    f.kind_name()
                )
            })?,
            None => Vec::new(),
        };
        let per = ragged_item(spec);
        let mut out = Vec::with_capacity(lengths.len());
        let mut at = 0usize;
        for l in lengths {
            let n = (l as usize).saturating_mul(per);
            let row = flat
                .get(at..at + n)
                .ok_or_else(|| format!("feature `{flat_key}` ends inside step {}", out.len()))?;
            out.push(row.to_vec());
            at += n;
        }
        Ok(out)
    }

    /// Decodes `bytes` and counts its steps from the per-step features of `specs` present in
    /// the record, which must agree.
    pub fn decode(bytes: &[u8], specs: &BTreeMap<String, Spec>) -> Result<Episode, String> {
        let features = example::decode(bytes)?;
        let mut steps: Option<(usize, &str)> = None;
        for s in specs.values().filter(|s| s.per_step) {
            let Some(t) = step_count(&features, s)? else {
                continue;
            };
            match steps {
                None => steps = Some((t, &s.key)),
                Some((t0, k0)) if t0 != t => {
                    return Err(format!(
                        "feature `{}` has {t} steps but `{k0}` has {t0}",
                        s.key
                    ));
                }
                Some(_) => {}
            }
        }
        Ok(Episode {
            features,
            steps: steps.map_or(0, |(t, _)| t),
        })
    }

    fn get(&self, spec: &Spec) -> Result<&Feature, String> {
        self.features.get(&spec.key).ok_or_else(|| {
            format!(
                "features.json names `{}` but the record has no such feature",
                spec.key
            )
        })
    }

    /// The numbers of a tensor feature: per step (`steps × n`) or for the episode (`n`).
    pub fn numbers(&self, spec: &Spec) -> Result<Vec<f64>, String> {
        let f = self.get(spec)?;
        let v = f.numbers().ok_or_else(|| {
            format!(
                "feature `{}` is {}, expected numbers",
                spec.key,
                f.kind_name()
            )
        })?;
        let n = spec.numbers_per_item().unwrap_or(0);
        let want = if spec.per_step { n * self.steps } else { n };
        if v.len() != want {
            return Err(format!(
                "feature `{}` has {} numbers, expected {want} ({})",
                spec.key,
                v.len(),
                spec.describe()
            ));
        }
        Ok(v)
    }

    /// The byte strings of an image or text feature, one per step (one for an episode feature).
    pub fn bytes(&self, spec: &Spec) -> Result<&[Vec<u8>], String> {
        let f = self.get(spec)?;
        let v = f.bytes().ok_or_else(|| {
            format!(
                "feature `{}` is {}, expected byte strings",
                spec.key,
                f.kind_name()
            )
        })?;
        let want = if spec.per_step { self.steps } else { 1 };
        if v.len() != want {
            return Err(format!(
                "feature `{}` has {} byte strings, expected {want}",
                spec.key,
                v.len()
            ));
        }
        Ok(v)
    }

    /// The text of a text feature (per step, or the episode's one), UTF-8 checked.
    pub fn texts(&self, spec: &Spec) -> Result<Vec<String>, String> {
        self.bytes(spec)?
            .iter()
            .map(|b| {
                String::from_utf8(b.clone())
                    .map_err(|_| format!("feature `{}` is not UTF-8 text", spec.key))
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::input::rlds::example::{BytesList, Example, Features, FloatList};
    use prost::Message;

    fn spec(key: &str, per_step: bool, kind: Kind) -> (String, Spec) {
        (
            key.to_string(),
            Spec {
                key: key.to_string(),
                per_step,
                kind,
            },
        )
    }

    fn specs() -> BTreeMap<String, Spec> {
        let t = |shape: Vec<i64>| Kind::Tensor {
            shape,
            dtype: "float64".into(),
        };
        [
            spec("steps/action", true, t(vec![2])),
            spec(
                "steps/image",
                true,
                Kind::Image {
                    shape: vec![2, 2, 3],
                    encoding: "png".into(),
                },
            ),
            spec("episode_metadata/pose", false, t(vec![6])),
            spec("steps/absent", true, t(vec![3])),
        ]
        .into_iter()
        .collect()
    }

    fn record(action: Vec<f32>, images: usize) -> Vec<u8> {
        let floats = |value| Feature {
            kind: Some(example::Kind::FloatList(FloatList { value })),
        };
        let feature = [
            ("steps/action".to_string(), floats(action)),
            ("episode_metadata/pose".to_string(), floats(vec![0.5; 6])),
            (
                "steps/image".to_string(),
                Feature {
                    kind: Some(example::Kind::BytesList(BytesList {
                        value: vec![b"png".to_vec(); images],
                    })),
                },
            ),
        ]
        .into_iter()
        .collect();
        Example {
            features: Some(Features { feature }),
        }
        .encode_to_vec()
    }

    #[test]
    fn steps_come_from_the_stacked_lists() {
        let s = specs();
        let ep = Episode::decode(&record(vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0], 3), &s).unwrap();
        assert_eq!(ep.steps, 3);
        assert_eq!(
            ep.numbers(&s["steps/action"]).unwrap(),
            [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
        );
        assert_eq!(ep.numbers(&s["episode_metadata/pose"]).unwrap(), [0.5; 6]);
        assert_eq!(ep.bytes(&s["steps/image"]).unwrap().len(), 3);
        let e = ep.numbers(&s["steps/absent"]).unwrap_err();
        assert!(e.contains("features.json names `steps/absent`"), "{e}");
        let e = ep.bytes(&s["steps/action"]).unwrap_err();
        assert!(e.contains("expected byte strings"), "{e}");
    }

    #[test]
    fn lengths_that_do_not_divide_or_agree_are_refused() {
        let s = specs();
        let e = Episode::decode(&record(vec![1.0; 5], 3), &s).err().unwrap();
        assert!(
            e.contains("`steps/action` has 5 values, not a multiple of its 2"),
            "{e}"
        );
        let e = Episode::decode(&record(vec![1.0; 4], 3), &s).err().unwrap();
        assert!(e.contains("steps"), "{e}");
        let e = Episode::decode(b"\x0a\xff\xff", &s).err().unwrap();
        assert!(e.contains("not a tf.train.Example"), "{e}");
    }
}

#[cfg(test)]
mod fuzz {
    //! Bounded mutation fuzzing of the record path: framing, Example, episode. Any byte flips,
    //! cuts and insertions end in `Ok` or `Err`, never a panic, and a length field never makes
    //! an allocation larger than the file.
    use super::tests_support::{framed_episode, specs};
    use super::*;
    use crate::input::rlds::tfrecord;
    use proptest::prelude::*;
    use std::io::Cursor;

    fn read_all(file: &[u8]) {
        let n = file.len() as u64;
        let Ok(at) = tfrecord::scan(&mut Cursor::new(file), n) else {
            return;
        };
        let s = specs();
        for a in at {
            assert!(a.len <= n);
            if let Ok(bytes) = tfrecord::read_record(&mut Cursor::new(file), a, n)
                && let Ok(ep) = Episode::decode(&bytes, &s)
            {
                for spec in s.values() {
                    let _ = ep.numbers(spec);
                    let _ = ep.bytes(spec);
                }
            }
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 256, failure_persistence: None, ..ProptestConfig::default() })]

        #[test]
        fn mutated_records_never_panic(
            flips in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 0..6),
            cut in any::<prop::sample::Index>(),
            insert in prop::collection::vec(any::<u8>(), 0..12),
            at in any::<prop::sample::Index>(),
            fix_crc in any::<bool>(),
        ) {
            let mut file = framed_episode();
            for (i, b) in flips {
                let i = i.index(file.len());
                file[i] ^= b;
            }
            let at = at.index(file.len());
            file.splice(at..at, insert);
            file.truncate(file.len() - cut.index(file.len() / 4 + 1));
            read_all(&file);
            if fix_crc && file.len() > 16 {
                // The same mutations with valid CRCs reach the protobuf decoder.
                let data = file[12..file.len() - 4].to_vec();
                read_all(&tfrecord::frame(&data));
            }
        }
    }
}

#[cfg(test)]
mod tests_support {
    use super::*;
    use crate::input::rlds::example::{BytesList, Example, Features, FloatList};
    use crate::input::rlds::tfrecord;
    use prost::Message;

    /// Specs for [`framed_episode`]'s features.
    pub fn specs() -> BTreeMap<String, Spec> {
        let t = |shape: Vec<i64>| Kind::Tensor {
            shape,
            dtype: "float32".into(),
        };
        [
            ("steps/action", true, t(vec![2])),
            (
                "steps/image",
                true,
                Kind::Image {
                    shape: vec![2, 2, 3],
                    encoding: "jpeg".into(),
                },
            ),
            ("steps/language_instruction", true, Kind::Text),
            ("episode_metadata/pose", false, t(vec![6])),
        ]
        .into_iter()
        .map(|(k, per_step, kind)| {
            (
                k.to_string(),
                Spec {
                    key: k.to_string(),
                    per_step,
                    kind,
                },
            )
        })
        .collect()
    }

    /// One framed record of a 3-step episode.
    pub fn framed_episode() -> Vec<u8> {
        let floats = |value| Feature {
            kind: Some(example::Kind::FloatList(FloatList { value })),
        };
        let bytes = |value| Feature {
            kind: Some(example::Kind::BytesList(BytesList { value })),
        };
        let feature = [
            ("steps/action".to_string(), floats(vec![0.25; 6])),
            ("episode_metadata/pose".to_string(), floats(vec![0.5; 6])),
            (
                "steps/image".to_string(),
                bytes(vec![b"\xff\xd8jpeg".to_vec(); 3]),
            ),
            (
                "steps/language_instruction".to_string(),
                bytes(vec![b"pick".to_vec(); 3]),
            ),
        ]
        .into_iter()
        .collect();
        tfrecord::frame(
            &Example {
                features: Some(Features { feature }),
            }
            .encode_to_vec(),
        )
    }
}
