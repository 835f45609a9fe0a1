//! The prefetching loader: worker threads decode batches (images to f32 CHW, targets for both
//! views, normalization) ahead of the training loop. Worker w makes batches start + w,
//! start + w + W, …, each into its own bounded channel, and the loop reads them round robin, so
//! the batch order never depends on thread timing.

use crate::actions::ACTION_DIM;
use crate::bank::Bank;
use crate::data::{Normalizer, TargetSpec, valid_mask};
use crate::error::{Result, TrainError};
use crate::sampler::{EpochCache, Item, Sampler};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::thread::JoinHandle;

/// One decoded batch, host-side, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct HostBatch {
    /// The batch's items, in order (B of them).
    pub items: Vec<Item>,
    /// Image height H, pixels.
    pub height: usize,
    /// Image width W, pixels.
    pub width: usize,
    /// Chunk length T.
    pub horizon: usize,
    /// Original views c: `[B, C, H, W]` in [0, 1]: RGB, then (with the mask channel) 1.
    pub image_c: Vec<f32>,
    /// Synthesized views c′: `[B, C, H, W]`: RGB, then (with the mask channel) the view's mask.
    pub image_s: Vec<f32>,
    /// Normalized state `[B, S]` as seen from the original views (empty when the bank has none).
    pub state: Vec<f32>,
    /// Normalized state `[B, S]` as seen from the synthesized views (equal to `state` unless the
    /// state is in the camera frame).
    pub state_s: Vec<f32>,
    /// Normalized targets `[B, T, 8]` of each view.
    pub target_c: Vec<f32>,
    /// Normalized targets `[B, T, 8]` of the synthesized views.
    pub target_s: Vec<f32>,
    /// The view matrices Ψ maps back with, `[B, 16]` row-major (`cam_from_robot` /
    /// `cam_k_from_robot` for camera-frame targets, the identity for robot-frame ones).
    pub psi_c: Vec<f64>,
    /// View matrices `[B, 16]` of the synthesized views.
    pub psi_s: Vec<f64>,
    /// `[B, T]` of 0/1.
    pub valid: Vec<f32>,
}

/// Makes batches from a bank, a sampler, the target spec and the normalizer.
pub struct BatchMaker {
    /// The bank the batches come from.
    pub bank: Arc<Bank>,
    /// Which (frame, view) items make up each batch.
    pub sampler: Sampler,
    /// Target frame and action representation.
    pub spec: TargetSpec,
    /// Normalization statistics of targets and state.
    pub norm: Normalizer,
    /// Append each view's validity mask as a 4th image plane (all 1 for the original view).
    pub mask_channel: bool,
    /// `--hole-augment`: the probability that an item's original view gets the holes of a
    /// random synthesized view of the bank (0 = never), and the seed of those draws.
    pub hole_augment: HoleAugment,
}

/// Hole-shaped masks on original views (`--hole-augment P`, issue #26): with probability
/// `p` an original view takes the mask of a synthesized view drawn uniformly from the whole
/// bank (any frame, any slot: a real hole shape) — its pixels outside that mask become black,
/// or are filled the way the bank filled its views (`fill_holes` in its config), and with the
/// mask channel its mask plane is that mask — so holes stop telling originals from
/// synthesized views. Draws come from `(seed, HOLES, batch · 2^20 + position)`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct HoleAugment {
    /// Probability per item.
    pub p: f64,
    /// The run's seed.
    pub seed: u64,
}

impl BatchMaker {
    /// Decodes batch `b`.
    pub fn make(&self, b: u64, cache: &mut EpochCache) -> Result<HostBatch> {
        let items = self.sampler.batch(b, cache);
        let (h, w) = self.bank.image_size();
        let t = self.bank.horizon;
        let n = items.len();
        let mut hb = HostBatch {
            items: items.clone(),
            height: h,
            width: w,
            horizon: t,
            image_c: Vec::with_capacity(n * 3 * h * w),
            image_s: Vec::with_capacity(n * 3 * h * w),
            state: Vec::new(),
            state_s: Vec::new(),
            target_c: Vec::with_capacity(n * t * ACTION_DIM),
            target_s: Vec::with_capacity(n * t * ACTION_DIM),
            psi_c: Vec::with_capacity(n * 16),
            psi_s: Vec::with_capacity(n * 16),
            valid: Vec::with_capacity(n * t),
        };
        for (i, it) in items.iter().enumerate() {
            let bank = &self.bank;
            let holes = self.holes_for(b, i);
            match holes {
                None => push_chw(bank.source_image(it.frame), h, w, &mut hb.image_c),
                Some(mask) => {
                    let img = self.with_holes(bank.source_image(it.frame), mask, h, w);
                    push_chw(&img, h, w, &mut hb.image_c);
                }
            }
            push_chw(bank.view(it.frame, it.view), h, w, &mut hb.image_s);
            if self.mask_channel {
                push_mask(holes, h, w, &mut hb.image_c);
                push_mask(Some(bank.mask(it.frame, it.view)), h, w, &mut hb.image_s);
            }
            let state = bank.state(it.frame);
            let chunk = self.spec.robot_chunk(bank, it.frame)?;
            for (m, target, psi, st) in [
                (
                    bank.cam_from_robot(it.frame),
                    &mut hb.target_c,
                    &mut hb.psi_c,
                    &mut hb.state,
                ),
                (
                    bank.cam_k_from_robot(it.frame, it.view),
                    &mut hb.target_s,
                    &mut hb.psi_s,
                    &mut hb.state_s,
                ),
            ] {
                for a in self.spec.targets(&chunk, &m) {
                    target.extend(self.norm.normalize(&a));
                }
                psi.extend(self.spec.view_matrix(&m));
                if let Some(s) = &state {
                    st.extend(self.norm.normalize_state(&self.spec.view_state(s, &m)));
                }
            }
            hb.valid.extend(valid_mask(bank, it.frame));
        }
        Ok(hb)
    }
}

impl BatchMaker {
    /// The mask item `i` of batch `b` puts on its original view, when `--hole-augment` draws
    /// one.
    fn holes_for(&self, b: u64, i: usize) -> Option<&[u8]> {
        use rand::Rng;
        let n = self.bank.len();
        let k = self.bank.views();
        if self.hole_augment.p <= 0.0 || n == 0 || k == 0 {
            return None;
        }
        let mut rng = crate::rng::rng_for(
            self.hole_augment.seed,
            crate::rng::HOLES,
            (b << 20) | i as u64,
        );
        if rng.random::<f64>() >= self.hole_augment.p {
            return None;
        }
        let frame = rng.random_range(0..n);
        let view = rng.random_range(0..k);
        Some(self.bank.mask(frame, view))
    }

    /// `rgb` with the pixels outside `mask` black, then filled as the bank fills its views.
    fn with_holes(&self, rgb: &[u8], mask: &[u8], h: usize, w: usize) -> Vec<u8> {
        let mut img = rgb[..3 * h * w].to_vec();
        for (p, &m) in mask.iter().take(h * w).enumerate() {
            if m == 0 {
                img[3 * p..3 * p + 3].fill(0);
            }
        }
        if let Some(viewbank::fill::FillHoles::PushPull) = self.bank.index.config.fill_holes {
            viewbank::fill::push_pull(&mut img, mask, w, h);
        }
        img
    }
}

/// Appends a validity-mask plane `[H, W]` of 0/1 (`None`: all 1, an original view).
pub fn push_mask(mask: Option<&[u8]>, h: usize, w: usize, out: &mut Vec<f32>) {
    match mask {
        Some(m) => out.extend(m.iter().take(h * w).map(|&v| f32::from(v.min(1)))),
        None => out.extend(std::iter::repeat_n(1.0f32, h * w)),
    }
}

/// RGB8 `[H, W, 3]` → appended `[3, H, W]` f32 in [0, 1].
pub fn push_chw(src: &[u8], h: usize, w: usize, out: &mut Vec<f32>) {
    let start = out.len();
    out.resize(start + 3 * h * w, 0.0);
    let dst = &mut out[start..];
    for (p, px) in src.chunks_exact(3).take(h * w).enumerate() {
        for c in 0..3 {
            dst[c * h * w + p] = f32::from(px[c]) / 255.0;
        }
    }
}

struct Worker {
    rx: Option<Receiver<Result<HostBatch>>>,
    handle: Option<JoinHandle<()>>,
}

/// Batches `start, start + 1, …` in order, decoded by `workers` threads (0: on the caller's
/// thread), each at most `prefetch` batches ahead.
pub struct Loader {
    maker: Arc<BatchMaker>,
    start: u64,
    next: u64,
    workers: Vec<Worker>,
    stop: Arc<AtomicBool>,
    cache: EpochCache,
}

impl Loader {
    /// Starts `workers` threads making batches from `start` on, each at most `prefetch` ahead.
    pub fn new(maker: Arc<BatchMaker>, start: u64, workers: usize, prefetch: usize) -> Loader {
        let stop = Arc::new(AtomicBool::new(false));
        let nw = workers as u64;
        let workers = (0..nw)
            .map(|w| {
                let (tx, rx): (SyncSender<Result<HostBatch>>, _) = sync_channel(prefetch.max(1));
                let (maker, stop) = (Arc::clone(&maker), Arc::clone(&stop));
                let handle = std::thread::spawn(move || {
                    let mut cache = EpochCache::default();
                    let mut b = start + w;
                    while !stop.load(Ordering::Relaxed) {
                        if tx.send(maker.make(b, &mut cache)).is_err() {
                            break;
                        }
                        b += nw;
                    }
                });
                Worker {
                    rx: Some(rx),
                    handle: Some(handle),
                }
            })
            .collect();
        Loader {
            maker,
            start,
            next: start,
            workers,
            stop,
            cache: EpochCache::default(),
        }
    }

    /// The next batch.
    pub fn next_batch(&mut self) -> Result<HostBatch> {
        let b = self.next;
        self.next += 1;
        if self.workers.is_empty() {
            return self.maker.make(b, &mut self.cache);
        }
        let w = ((b - self.start) % self.workers.len() as u64) as usize;
        let rx = self.workers[w]
            .rx
            .as_ref()
            .ok_or(TrainError::LoaderStopped)?;
        rx.recv().map_err(|_| TrainError::LoaderStopped)?
    }
}

impl Drop for Loader {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for w in &mut self.workers {
            w.rx.take(); // unblocks a worker waiting to send
        }
        for w in &mut self.workers {
            if let Some(h) = w.handle.take() {
                let _ = h.join();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::actions::{ActionRepr, FrameChange};
    use crate::data::{Split, TargetFrame};
    use crate::testutil::make_bank;

    fn maker(dir: &std::path::Path, frame: TargetFrame, seed: u64) -> Result<BatchMaker> {
        let bank = Arc::new(Bank::open(dir)?);
        let split = Split::new(&bank, 0.0)?;
        let spec = TargetSpec {
            frame,
            repr: ActionRepr::Absolute,
            state_frame: TargetFrame::Robot,
        };
        let norm = Normalizer::fit(&bank, &split.train, &spec)?;
        let sampler = Sampler::new(split.train, 4, bank.views(), seed)?;
        Ok(BatchMaker {
            bank,
            sampler,
            spec,
            norm,
            mask_channel: false,
            hole_augment: HoleAugment::default(),
        })
    }

    #[test]
    fn workers_give_the_same_batches_in_order() -> Result<()> {
        let d = tempfile::tempdir().map_err(|e| TrainError::io("tempdir", "/tmp", e))?;
        make_bank(d.path());
        let m = Arc::new(maker(d.path(), TargetFrame::Camera, 7)?);
        let mut serial = Loader::new(Arc::clone(&m), 3, 0, 1);
        let mut par = Loader::new(Arc::clone(&m), 3, 3, 2);
        for _ in 0..7 {
            assert_eq!(serial.next_batch()?, par.next_batch()?);
        }
        drop(par); // joins its workers
        let again = Arc::new(maker(d.path(), TargetFrame::Camera, 7)?);
        assert_eq!(
            again.make(5, &mut EpochCache::default())?,
            m.make(5, &mut EpochCache::default())?
        );
        Ok(())
    }

    #[test]
    fn a_pair_holds_both_views_and_their_targets() -> Result<()> {
        let d = tempfile::tempdir().map_err(|e| TrainError::io("tempdir", "/tmp", e))?;
        make_bank(d.path());
        let m = maker(d.path(), TargetFrame::Camera, 1)?;
        let hb = m.make(0, &mut EpochCache::default())?;
        let (h, w, t) = (48, 64, 8);
        assert_eq!(
            (hb.image_c.len(), hb.target_s.len(), hb.valid.len()),
            (4 * 3 * h * w, 4 * t * 8, 4 * t)
        );
        let it = hb.items[1];
        // Pixel (row 5, col 7), green channel, of the synthesized view.
        let px = m.bank.view(it.frame, it.view)[(5 * w + 7) * 3 + 1];
        assert_eq!(
            hb.image_s[3 * h * w + h * w + 5 * w + 7],
            f32::from(px) / 255.0
        );
        // Target of position 2 for view c′: the camera-frame target, normalized.
        let mk = m.bank.cam_k_from_robot(it.frame, it.view);
        let a = FrameChange::robot_to_camera(&mk, ActionRepr::Absolute)
            .apply(&m.bank.actions(it.frame)[2]);
        let want = m.norm.normalize(&a);
        assert_eq!(&hb.target_s[(t + 2) * 8..(t + 3) * 8], &want[..]);
        assert_eq!(&hb.psi_s[16..32], &mk[..]);
        // Over the fitted data the normalized targets have mean ≈ 0 (checked on the first dim).
        let mut sum = 0.0;
        let mut n = 0.0;
        for i in 0..m.bank.len() {
            let mut mats = vec![m.bank.cam_from_robot(i)];
            mats.extend((0..10).map(|k| m.bank.cam_k_from_robot(i, k)));
            for mm in mats {
                for a in m.spec.targets(&m.bank.actions(i), &mm) {
                    sum += f64::from(m.norm.normalize(&a)[0]);
                    n += 1.0;
                }
            }
        }
        assert!((sum / n).abs() < 1e-6);
        // Robot-frame targets ignore the view: both views share one target, Ψ is the identity.
        let r = maker(d.path(), TargetFrame::Robot, 1)?.make(0, &mut EpochCache::default())?;
        assert_eq!(r.target_c, r.target_s);
        assert_eq!(&r.psi_s[..16], &crate::data::IDENTITY[..]);
        Ok(())
    }

    #[test]
    fn hole_augment_puts_a_banks_hole_shape_on_the_original_and_is_deterministic() -> Result<()> {
        let d = tempfile::tempdir().map_err(|e| TrainError::io("tempdir", "/tmp", e))?;
        make_bank(d.path());
        let plain = maker(d.path(), TargetFrame::Camera, 3)?;
        let mut holed = maker(d.path(), TargetFrame::Camera, 3)?;
        holed.mask_channel = true;
        holed.hole_augment = HoleAugment { p: 1.0, seed: 3 };
        let (h, w) = plain.bank.image_size();
        let (a, b) = (
            plain.make(2, &mut EpochCache::default())?,
            holed.make(2, &mut EpochCache::default())?,
        );
        assert_eq!(
            b,
            holed.make(2, &mut EpochCache::default())?,
            "deterministic"
        );
        // The synthesized views and the targets are untouched.
        assert_eq!(a.target_c, b.target_c);
        let (c3, c4) = (3 * h * w, 4 * h * w);
        let mut masked_pixels = 0;
        for (i, _) in a.items.iter().enumerate() {
            let mask = &b.image_c[i * c4 + c3..(i + 1) * c4];
            // The mask plane is some view's mask of the bank.
            let is_a_bank_mask = (0..b_len(&holed)).any(|f| {
                (0..holed.bank.views()).any(|k| {
                    holed
                        .bank
                        .mask(f, k)
                        .iter()
                        .zip(mask)
                        .all(|(&m, &p)| f32::from(m.min(1)) == p)
                })
            });
            assert!(
                is_a_bank_mask,
                "item {i}: its mask plane is a mask of the bank"
            );
            for (p, &mp) in mask.iter().enumerate() {
                for c in 0..3 {
                    let got = b.image_c[i * c4 + c * h * w + p];
                    let orig = a.image_c[i * c3 + c * h * w + p];
                    if mp == 0.0 {
                        assert_eq!(got, 0.0);
                        masked_pixels += 1;
                    } else {
                        assert_eq!(got, orig);
                    }
                }
            }
        }
        assert!(masked_pixels > 0, "the test bank's masks have holes");
        // p = 0 changes nothing; p outside [0, 1] is refused by the config check.
        let mut off = maker(d.path(), TargetFrame::Camera, 3)?;
        off.hole_augment = HoleAugment { p: 0.0, seed: 3 };
        assert_eq!(off.make(2, &mut EpochCache::default())?, a);
        Ok(())
    }

    fn b_len(m: &BatchMaker) -> usize {
        m.bank.len()
    }
}
