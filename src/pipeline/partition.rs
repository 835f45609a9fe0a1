//! `--partition`: which shards a process makes. One parser for every spelling (`I/N`, `slurm`,
//! `slurm/N`), used by the CLI and the library alike.

use serde::Serialize;
use std::str::FromStr;

/// Which shards this process makes: a contiguous range, the `index`-th of `count` near-equal
/// ranges ([`Partition::shards`]), so that a task reads only its own stretch of the input.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct Partition {
    /// This process's index I, in `0..count`.
    pub index: usize,
    /// The number of partitions N (≥ 1).
    pub count: usize,
}

impl Default for Partition {
    fn default() -> Self {
        Partition::ALL
    }
}

impl Partition {
    /// The whole bank.
    pub const ALL: Partition = Partition { index: 0, count: 1 };

    /// Parses `I/N` (0 ≤ I < N), `slurm` or `slurm/N`, reading Slurm's variables from the
    /// process environment. Errors are one-line usage messages.
    pub fn parse(s: &str) -> Result<Partition, String> {
        Partition::parse_with_env(s, |k| std::env::var(k).ok())
    }

    /// [`Partition::parse`] with the environment given as a lookup function (for tests).
    pub fn parse_with_env(
        s: &str,
        get: impl Fn(&str) -> Option<String>,
    ) -> Result<Partition, String> {
        if s == "slurm" {
            return Partition::from_slurm(get);
        }
        if let Some(n) = s.strip_prefix("slurm/") {
            return Partition::from_slurm_with_count(n, get);
        }
        let (i, n) = s
            .split_once('/')
            .ok_or_else(|| format!("--partition must be I/N (e.g. 0/4) or `slurm`, got `{s}`"))?;
        let index: usize = i
            .trim()
            .parse()
            .map_err(|_| format!("--partition: bad index `{i}`"))?;
        let count: usize = n
            .trim()
            .parse()
            .map_err(|_| format!("--partition: bad count `{n}`"))?;
        if count == 0 || index >= count {
            return Err(format!("--partition {s}: need 0 ≤ I < N"));
        }
        Ok(Partition { index, count })
    }

    /// From Slurm's job-array variables: `SLURM_ARRAY_TASK_ID` (minus `SLURM_ARRAY_TASK_MIN`
    /// when set) of `SLURM_ARRAY_TASK_COUNT`.
    pub fn from_slurm(get: impl Fn(&str) -> Option<String>) -> Result<Partition, String> {
        let num = |key: &str| -> Result<Option<usize>, String> {
            match get(key) {
                None => Ok(None),
                Some(v) => v
                    .trim()
                    .parse()
                    .map(Some)
                    .map_err(|_| format!("{key}=`{v}` is not a number")),
            }
        };
        let id = num("SLURM_ARRAY_TASK_ID")?.ok_or(
            "--partition slurm: SLURM_ARRAY_TASK_ID is not set (not inside a Slurm job array?)",
        )?;
        let count = num("SLURM_ARRAY_TASK_COUNT")?
            .ok_or("--partition slurm: SLURM_ARRAY_TASK_COUNT is not set")?;
        let min = num("SLURM_ARRAY_TASK_MIN")?.unwrap_or(0);
        let index = id
            .checked_sub(min)
            .ok_or("--partition slurm: SLURM_ARRAY_TASK_ID < SLURM_ARRAY_TASK_MIN")?;
        if count == 0 || index >= count {
            return Err(format!(
                "--partition slurm: task {index} of {count} is out of range (array must be contiguous)"
            ));
        }
        Ok(Partition { index, count })
    }

    /// `slurm/N`: index = `SLURM_ARRAY_TASK_ID` as is, count = N. Unlike `slurm`, this stays
    /// right when one task of an array is resubmitted on its own (`sbatch --array=1`), where
    /// Slurm's own task count and minimum describe the resubmission, not the original array.
    pub fn from_slurm_with_count(
        n: &str,
        get: impl Fn(&str) -> Option<String>,
    ) -> Result<Partition, String> {
        let count: usize = n
            .trim()
            .parse()
            .map_err(|_| format!("--partition slurm/N: bad count `{n}`"))?;
        let id = get("SLURM_ARRAY_TASK_ID").ok_or(
            "--partition slurm/N: SLURM_ARRAY_TASK_ID is not set (not inside a Slurm job array?)",
        )?;
        let index: usize = id
            .trim()
            .parse()
            .map_err(|_| format!("SLURM_ARRAY_TASK_ID=`{id}` is not a number"))?;
        if count == 0 || index >= count {
            return Err(format!(
                "--partition slurm/{count}: task {index} is out of range"
            ));
        }
        Ok(Partition { index, count })
    }

    /// The shards of this partition among `total` shards: `[I·S/N, (I+1)·S/N)` (empty when
    /// there are fewer shards than partitions and this one gets none).
    pub fn shards(&self, total: usize) -> std::ops::Range<usize> {
        let at = |i: usize| ((i as u128 * total as u128) / self.count as u128) as usize;
        at(self.index)..at(self.index + 1)
    }
}

impl FromStr for Partition {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Partition::parse(s)
    }
}

impl std::fmt::Display for Partition {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env(pairs: &'static [(&'static str, &'static str)]) -> impl Fn(&str) -> Option<String> {
        move |k: &str| {
            pairs
                .iter()
                .find(|(a, _)| *a == k)
                .map(|(_, v)| v.to_string())
        }
    }

    #[test]
    fn partitions_tile_the_shards_in_contiguous_ranges() {
        for (total, count) in [(10, 3), (3, 5), (1, 1), (0, 2), (16, 4), (7, 7)] {
            let mut next = 0;
            for index in 0..count {
                let r = Partition { index, count }.shards(total);
                assert_eq!(r.start, next, "{total} shards, {index}/{count}");
                assert!(r.len() <= total.div_ceil(count) && r.len() + 1 >= total / count);
                next = r.end;
            }
            assert_eq!(next, total);
        }
    }

    #[test]
    fn partition_parsing() {
        assert_eq!(
            Partition::parse("1/3"),
            Ok(Partition { index: 1, count: 3 })
        );
        assert!(Partition::parse("3/3").is_err());
        assert!(Partition::parse("0/0").is_err());
        assert!(Partition::parse("x").is_err());
        assert_eq!(
            Partition::from_slurm(env(&[
                ("SLURM_ARRAY_TASK_ID", "2"),
                ("SLURM_ARRAY_TASK_COUNT", "3")
            ])),
            Ok(Partition { index: 2, count: 3 })
        );
        assert_eq!(
            Partition::from_slurm(env(&[
                ("SLURM_ARRAY_TASK_ID", "5"),
                ("SLURM_ARRAY_TASK_MIN", "4"),
                ("SLURM_ARRAY_TASK_COUNT", "3")
            ])),
            Ok(Partition { index: 1, count: 3 })
        );
        assert!(Partition::from_slurm(env(&[])).is_err());
        // A resubmitted single task (--array=1) keeps its place with slurm/N.
        assert_eq!(
            Partition::from_slurm_with_count(
                "3",
                env(&[
                    ("SLURM_ARRAY_TASK_ID", "1"),
                    ("SLURM_ARRAY_TASK_MIN", "1"),
                    ("SLURM_ARRAY_TASK_COUNT", "1")
                ])
            ),
            Ok(Partition { index: 1, count: 3 })
        );
        assert!(
            Partition::from_slurm_with_count("3", env(&[("SLURM_ARRAY_TASK_ID", "3")])).is_err()
        );
    }

    #[test]
    fn every_spelling_goes_through_one_parser() {
        let e = env(&[
            ("SLURM_ARRAY_TASK_ID", "2"),
            ("SLURM_ARRAY_TASK_COUNT", "3"),
        ]);
        assert_eq!(
            Partition::parse_with_env("slurm", &e),
            Ok(Partition { index: 2, count: 3 })
        );
        assert_eq!(
            Partition::parse_with_env("slurm/5", &e),
            Ok(Partition { index: 2, count: 5 })
        );
        assert_eq!(
            "2/7".parse::<Partition>(),
            Ok(Partition { index: 2, count: 7 })
        );
        assert_eq!(Partition { index: 2, count: 7 }.to_string(), "2/7");
    }
}
