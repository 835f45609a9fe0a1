//! The seeded sampler: an endless stream of (frame, synthesized view) items, batched.
//!
//! Item n of the stream belongs to epoch e = n / N (N training frames) and is entry n mod N of
//! that epoch's permutation (Fisher–Yates from stream (seed, PERMUTATION, e)); its synthesized
//! view c′ is drawn uniformly from the frame's K views by stream (seed, VIEW, n) — a fresh draw
//! every time the frame comes round. Batch b holds items bB..(b+1)B, so batch b is a pure
//! function of (seed, b): the same seed gives the same batches, and resuming at step s is exact.

use crate::error::{Result, TrainError};
use crate::rng::{self, rng_for};
use rand::Rng;

/// One training example: a frame and the synthesized view paired with its original view.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Item {
    /// Bank frame index.
    pub frame: usize,
    /// Index of the synthesized view c′ among the frame's K views.
    pub view: usize,
}

/// The sampler.
#[derive(Clone, Debug)]
pub struct Sampler {
    frames: Vec<usize>,
    batch: usize,
    views: usize,
    seed: u64,
}

/// A cached epoch permutation (each loader worker keeps one).
#[derive(Default)]
pub struct EpochCache {
    epoch: Option<u64>,
    perm: Vec<usize>,
}

impl Sampler {
    /// Over `frames` (bank indices), `batch` items per batch, `views` synthesized views each.
    pub fn new(frames: Vec<usize>, batch: usize, views: usize, seed: u64) -> Result<Sampler> {
        if frames.is_empty() {
            return Err(TrainError::Config(
                "no training frames (is --holdout too large?)".into(),
            ));
        }
        if batch == 0 || views == 0 {
            return Err(TrainError::Config(format!(
                "--batch ({batch}) and the bank's views ({views}) must be at least 1"
            )));
        }
        Ok(Sampler {
            frames,
            batch,
            views,
            seed,
        })
    }

    /// Items per batch.
    pub fn batch_size(&self) -> usize {
        self.batch
    }

    /// Steps per epoch: ⌈N / B⌉ (the warm-up length).
    pub fn steps_per_epoch(&self) -> usize {
        self.frames.len().div_ceil(self.batch)
    }

    /// The items of batch `b`.
    pub fn batch(&self, b: u64, cache: &mut EpochCache) -> Vec<Item> {
        let n_frames = self.frames.len() as u64;
        (0..self.batch as u64)
            .map(|j| {
                let n = b * self.batch as u64 + j;
                let epoch = n / n_frames;
                if cache.epoch != Some(epoch) {
                    cache.perm = self.permutation(epoch);
                    cache.epoch = Some(epoch);
                }
                let frame = cache.perm[(n % n_frames) as usize];
                let view = rng_for(self.seed, rng::VIEW, n).random_range(0..self.views);
                Item { frame, view }
            })
            .collect()
    }

    fn permutation(&self, epoch: u64) -> Vec<usize> {
        let mut p = self.frames.clone();
        let mut r = rng_for(self.seed, rng::PERMUTATION, epoch);
        for i in (1..p.len()).rev() {
            p.swap(i, r.random_range(0..=i));
        }
        p
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_batches_and_epochs_cover_every_frame() -> Result<()> {
        let s = Sampler::new((10..17).collect(), 3, 10, 42)?;
        let mut c = EpochCache::default();
        let a: Vec<Vec<Item>> = (0..10).map(|b| s.batch(b, &mut c)).collect();
        let mut c2 = EpochCache::default();
        let b: Vec<Vec<Item>> = (0..10).rev().map(|b| s.batch(b, &mut c2)).collect();
        assert_eq!(a, b.into_iter().rev().collect::<Vec<_>>());
        // The first 7 items (one epoch) are a permutation of the frames.
        let mut first: Vec<usize> = a.concat()[..7].iter().map(|i| i.frame).collect();
        first.sort();
        assert_eq!(first, (10..17).collect::<Vec<_>>());
        // Views are drawn afresh: over 30 items, more than one view appears, all < 10.
        let views: Vec<usize> = a.concat().iter().map(|i| i.view).collect();
        assert!(views.iter().all(|&v| v < 10) && views.iter().any(|&v| v != views[0]));
        let other = Sampler::new((10..17).collect(), 3, 10, 43)?;
        assert_ne!(other.batch(0, &mut EpochCache::default()), a[0]);
        assert_eq!(s.steps_per_epoch(), 3);
        Ok(())
    }
}
