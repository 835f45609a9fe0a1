//! Counting an episode's steps without reading its data: a walk over the protobuf framing of
//! the record's `tf.train.Example` that reads the keys of its features and the list headers of
//! the one feature it needs, and seeks over everything else (the images, which are nearly all
//! of an RLDS record's bytes). Every length is checked against the message that holds it, so a
//! corrupt record is an error, never a read past it or an allocation its length field asks
//! for. The data CRC cannot be checked without reading the data: the run that loads the
//! episode checks it (docs/RLDS.md, "Scale").

use std::collections::HashMap;
use std::io::{BufRead, Seek, SeekFrom};

/// What the walk found in one record.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Probe {
    /// The episode's steps, from the first per-step feature met that tells them; `None` when
    /// the record has none of the features asked about (an episode of 0 steps).
    pub steps: Option<usize>,
    /// The text of the name feature asked for, when present.
    pub name: Option<String>,
}

/// How a per-step feature tells the step count: `count / per`, where count is its list's
/// number of values.
pub type StepKeys = HashMap<String, usize>;

/// Longest key read (longer ones are not TFDS feature keys and are skipped).
const MAX_KEY: u64 = 4096;
/// Longest episode name read.
const MAX_NAME: u64 = 1 << 20;

struct Walker<'r, R> {
    r: &'r mut R,
    /// Absolute position of the next byte.
    pos: u64,
}

impl<R: BufRead + Seek> Walker<'_, R> {
    fn byte(&mut self, end: u64) -> Result<u8, String> {
        if self.pos >= end {
            return Err(format!(
                "a field runs past its message at byte {}",
                self.pos
            ));
        }
        let mut b = [0u8];
        self.r
            .read_exact(&mut b)
            .map_err(|e| format!("reading byte {}: {e}", self.pos))?;
        self.pos += 1;
        Ok(b[0])
    }

    fn varint(&mut self, end: u64) -> Result<u64, String> {
        let mut v = 0u64;
        for i in 0..10 {
            let b = self.byte(end)?;
            v |= u64::from(b & 0x7f) << (7 * i);
            if b & 0x80 == 0 {
                return Ok(v);
            }
        }
        Err(format!(
            "a varint longer than 10 bytes at byte {}",
            self.pos
        ))
    }

    /// A length-delimited field's length, checked to fit before `end`; returns its end.
    fn len(&mut self, end: u64) -> Result<u64, String> {
        let n = self.varint(end)?;
        match self.pos.checked_add(n) {
            Some(e) if e <= end => Ok(e),
            _ => Err(format!(
                "a field at byte {} says {n} bytes but its message ends at byte {end}",
                self.pos
            )),
        }
    }

    fn skip_to(&mut self, to: u64) -> Result<(), String> {
        let by = i64::try_from(to - self.pos).map_err(|_| "a field too long to skip")?;
        self.r
            .seek_relative(by)
            .map_err(|e| format!("seeking to byte {to}: {e}"))?;
        self.pos = to;
        Ok(())
    }

    fn seek(&mut self, to: u64) -> Result<(), String> {
        self.r
            .seek(SeekFrom::Start(to))
            .map_err(|e| format!("seeking to byte {to}: {e}"))?;
        self.pos = to;
        Ok(())
    }

    /// Skips the value of a field of `wire` type.
    fn skip(&mut self, wire: u64, end: u64) -> Result<(), String> {
        match wire {
            0 => self.varint(end).map(drop),
            1 | 5 => {
                let to = self.pos + if wire == 1 { 8 } else { 4 };
                if to > end {
                    return Err(format!(
                        "a fixed field runs past its message at byte {}",
                        self.pos
                    ));
                }
                self.skip_to(to)
            }
            2 => {
                let to = self.len(end)?;
                self.skip_to(to)
            }
            w => Err(format!(
                "wire type {w} at byte {} (not a tf.train.Example)",
                self.pos
            )),
        }
    }

    fn bytes(&mut self, end: u64, max: u64) -> Result<Option<Vec<u8>>, String> {
        let to = self.len(end)?;
        if to - self.pos > max {
            self.skip_to(to)?;
            return Ok(None);
        }
        let mut v = vec![0u8; (to - self.pos) as usize];
        self.r
            .read_exact(&mut v)
            .map_err(|e| format!("reading byte {}: {e}", self.pos))?;
        self.pos = to;
        Ok(Some(v))
    }

    /// The number of values of the `Feature` message in `[self.pos, end)`, and for a
    /// bytes_list of one value, that value (when `want_text`).
    fn feature(&mut self, end: u64, want_text: bool) -> Result<(u64, Option<Vec<u8>>), String> {
        let mut count = 0u64;
        let mut text = None;
        while self.pos < end {
            let tag = self.varint(end)?;
            let (field, wire) = (tag >> 3, tag & 7);
            if !(1..=3).contains(&field) || wire != 2 {
                self.skip(wire, end)?;
                continue;
            }
            let list_end = self.len(end)?;
            while self.pos < list_end {
                let tag = self.varint(list_end)?;
                let (f, w) = (tag >> 3, tag & 7);
                match (field, f, w) {
                    // float_list, packed: 4 bytes a value.
                    (2, 1, 2) => {
                        let e = self.len(list_end)?;
                        count += (e - self.pos) / 4;
                        self.skip_to(e)?;
                    }
                    (2, 1, 5) => {
                        count += 1;
                        self.skip(5, list_end)?;
                    }
                    // int64_list, packed: count the varints' last bytes.
                    (3, 1, 2) => {
                        let e = self.len(list_end)?;
                        while self.pos < e {
                            if self.byte(e)? & 0x80 == 0 {
                                count += 1;
                            }
                        }
                    }
                    (3, 1, 0) => {
                        count += 1;
                        self.varint(list_end)?;
                    }
                    // bytes_list: one length-delimited value each.
                    (1, 1, 2) => {
                        count += 1;
                        if want_text && count == 1 {
                            text = self.bytes(list_end, MAX_NAME)?;
                        } else {
                            let e = self.len(list_end)?;
                            self.skip_to(e)?;
                        }
                    }
                    (_, _, w) => self.skip(w, list_end)?,
                }
            }
        }
        Ok((count, if count == 1 { text } else { None }))
    }
}

/// Walks the Example whose data are the `len` bytes at `start` of `r`: the step count from
/// the first feature of `step_keys` met, and the text of `name_key`; stops once it has what
/// it was asked for.
pub fn probe<R: BufRead + Seek>(
    r: &mut R,
    start: u64,
    len: u64,
    step_keys: &StepKeys,
    name_key: Option<&str>,
) -> Result<Probe, String> {
    let end = start + len;
    let mut w = Walker { r, pos: start };
    w.seek(start)?;
    let mut out = Probe::default();
    let done = |p: &Probe| p.steps.is_some() && (name_key.is_none() || p.name.is_some());
    while w.pos < end && !done(&out) {
        let tag = w.varint(end)?;
        if tag != (1 << 3 | 2) {
            w.skip(tag & 7, end)?;
            continue;
        }
        let features_end = w.len(end)?;
        while w.pos < features_end && !done(&out) {
            let tag = w.varint(features_end)?;
            if tag != (1 << 3 | 2) {
                w.skip(tag & 7, features_end)?;
                continue;
            }
            let entry_end = w.len(features_end)?;
            let mut key: Option<Vec<u8>> = None;
            let mut value: Option<(u64, u64)> = None;
            while w.pos < entry_end {
                let tag = w.varint(entry_end)?;
                match tag {
                    0x0a => key = w.bytes(entry_end, MAX_KEY)?,
                    0x12 => {
                        let e = w.len(entry_end)?;
                        value = Some((w.pos, e));
                        w.skip_to(e)?;
                    }
                    t => w.skip(t & 7, entry_end)?,
                }
            }
            let (Some(key), Some((v_start, v_end))) = (key, value) else {
                continue;
            };
            let key = String::from_utf8_lossy(&key);
            let per = step_keys.get(key.as_ref()).filter(|_| out.steps.is_none());
            let is_name = name_key == Some(key.as_ref()) && out.name.is_none();
            if per.is_none() && !is_name {
                continue;
            }
            w.seek(v_start)?;
            let (count, text) = w.feature(v_end, is_name)?;
            if let Some(&per) = per {
                if per == 0 || count % per as u64 != 0 {
                    return Err(format!(
                        "feature `{key}` has {count} values, not a multiple of its {per} per step"
                    ));
                }
                out.steps = Some((count / per as u64) as usize);
            }
            if is_name {
                let t = text.ok_or_else(|| format!("feature `{key}` is not one text"))?;
                out.name = Some(
                    String::from_utf8(t)
                        .map_err(|_| format!("feature `{key}` is not UTF-8 text"))?,
                );
            }
            w.seek(entry_end)?;
        }
        w.seek(features_end)?;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::input::rlds::example::{self, Feature};
    use proptest::prelude::*;
    use std::collections::BTreeMap;
    use std::io::{BufReader, Cursor, Read};

    fn record(steps: usize) -> Vec<u8> {
        let mut f = BTreeMap::new();
        f.insert(
            "episode_metadata/file_path".to_string(),
            Feature::from_bytes(vec![b"/data/ep_7.h5".to_vec()]),
        );
        f.insert(
            "steps/action".to_string(),
            Feature::from_floats(vec![0.5; steps * 7]),
        );
        f.insert(
            "steps/is_first".to_string(),
            Feature::from_ints((0..steps).map(|i| i64::from(i == 0) - 300).collect()),
        );
        f.insert(
            "steps/observation/image".to_string(),
            Feature::from_bytes(vec![vec![9u8; 5000]; steps]),
        );
        example::encode(f)
    }

    fn keys(k: &[(&str, usize)]) -> StepKeys {
        k.iter().map(|(k, n)| (k.to_string(), *n)).collect()
    }

    fn walk(data: &[u8], k: &StepKeys, name: Option<&str>) -> Result<Probe, String> {
        // The record at byte 100 of a file, as in a shard.
        let mut file = vec![0u8; 100];
        file.extend_from_slice(data);
        let mut r = BufReader::new(Cursor::new(file));
        probe(&mut r, 100, data.len() as u64, k, name)
    }

    #[test]
    fn counts_steps_from_any_list_kind_and_reads_the_name() {
        let data = record(6);
        let name = Some("episode_metadata/file_path");
        for (key, per) in [
            ("steps/action", 7),
            ("steps/is_first", 1),
            ("steps/observation/image", 1),
        ] {
            let p = walk(&data, &keys(&[(key, per)]), name).unwrap();
            assert_eq!(p.steps, Some(6), "{key}");
            assert_eq!(p.name.as_deref(), Some("/data/ep_7.h5"));
        }
        // The full decode agrees.
        let f = example::decode(&data).unwrap();
        assert_eq!(f["steps/action"].len(), 42);
        let none = walk(&data, &keys(&[("steps/other", 1)]), None).unwrap();
        assert_eq!(none, Probe::default());
        assert!(
            walk(&data, &keys(&[("steps/action", 5)]), None)
                .unwrap_err()
                .contains("not a multiple of its 5")
        );
    }

    #[test]
    fn reads_little_of_an_image_heavy_record() {
        // Counted by the bytes the reader hands out: the keys and the action list's header,
        // not the 6 × 5000 image bytes.
        struct Counting<R>(R, u64);
        impl<R: Read> Read for Counting<R> {
            fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
                let n = self.0.read(buf)?;
                self.1 += n as u64;
                Ok(n)
            }
        }
        impl<R: Seek> Seek for Counting<R> {
            fn seek(&mut self, p: SeekFrom) -> std::io::Result<u64> {
                self.0.seek(p)
            }
        }
        let mut f = BTreeMap::new();
        f.insert(
            "a/image".to_string(),
            Feature::from_bytes(vec![vec![1u8; 200_000]; 6]),
        );
        f.insert(
            "steps/action".to_string(),
            Feature::from_floats(vec![0.0; 42]),
        );
        let data = example::encode(f);
        let mut r = BufReader::with_capacity(512, Counting(Cursor::new(data.clone()), 0));
        let p = probe(
            &mut r,
            0,
            data.len() as u64,
            &keys(&[("steps/action", 7)]),
            None,
        )
        .unwrap();
        assert_eq!(p.steps, Some(6));
        let read = r.into_inner().1;
        assert!(read < 4096, "read {read} of {} bytes", data.len());
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 256, failure_persistence: None, ..ProptestConfig::default() })]
        /// Mutated records: an error or an answer, never a panic or a read outside the record.
        #[test]
        fn mutations_never_panic(flips in proptest::collection::vec((0usize..4000, any::<u8>()), 1..8), cut in 0usize..4000) {
            let mut data = record(3);
            for (at, b) in flips {
                let i = at % data.len();
                data[i] = b;
            }
            data.truncate(cut.max(1).min(data.len()));
            let k = keys(&[("steps/action", 7), ("steps/is_first", 1)]);
            let _ = walk(&data, &k, Some("episode_metadata/file_path"));
        }
    }
}
