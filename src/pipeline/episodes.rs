//! `--perturb-per episode`: view slot k of every frame of an episode gets one ΔT, a camera
//! moved for the whole recording. [`choose`] picks it before the stages run; the stages then
//! render each frame with its episode's ΔTs (`render.rs`).
//!
//! # Behaviour
//! - **Candidates**: attempt n of slot k is the n-th draw of
//!   [`crate::perturb::episode_rng`]`(seed, episode, k)`.
//! - **Kept**: the first attempt whose coverage reaches `--min-coverage` on every *evaluated*
//!   frame of the episode; when none of `--max-attempts` attempts (per slot) does, the one with
//!   the largest minimum coverage over those frames (the first on a tie), recorded as not
//!   reached.
//! - **Evaluated frames**: the episode's frames that have geometry and whose metadata fits the
//!   shard header. A frame failing `no geometry` or `metadata too large` fails whatever the ΔT,
//!   so it is left out (else one frame without depth would make every attempt's minimum 0). An
//!   episode with no evaluated frame keeps attempt 0, with `min_coverage` null and `reached`
//!   false; none of its frames is written. No frame fails `coverage` in this mode: every frame
//!   with geometry is written with its episode's ΔTs, its `coverage` tensor says how much each
//!   view covers, and the episode's record says whether the slot reached the minimum.
//! - **Rounds**: attempts are evaluated in passes over the episode's frames; pass r evaluates
//!   attempts `2^r − 1 .. 2^(r+1) − 1` of the slots not yet settled, so an episode whose first
//!   attempts all reach the minimum costs one pass, and `--max-attempts` A at most
//!   ⌈log₂(A + 1)⌉. The result is the one evaluating attempts one at a time would give.
//! - **Partitions, resume**: the choice depends on the seed, the episode's name, k and the
//!   episode's own frames only. A task's window is widened to whole episodes ([`widen`]), so a
//!   task whose shards cut an episode reads (metadata) and evaluates (pixels) the episode's
//!   frames outside its range too, and makes the same choice as its neighbour; a rerun
//!   evaluates the episodes of the shards still to do (those of kept shards are not needed).
//!   A shard's `inputs_blake3` covers its episodes' frames (`Plan::shard_inputs`; each
//!   episode hashed once per run).
//!
//! **Cost and memory.** Per round one more decode + geometry + render pass over the episodes'
//! frames, streamed in geometry chunks (memory: a chunk's images and depth, and per frame at
//! most `views` candidate buffers at a time); the choice is a few numbers per slot. A task
//! also holds the metadata of its boundary episodes' frames outside its range, and (directory
//! format) reads every manifest line's `id` and `episode` once to find the episodes.

use super::plan::Plan;
use super::render::{Prepared, frame_surface, render_candidates};
pub(crate) use super::spans::{Choices, SlotView, episodes_in, whole_episodes};
use crate::bank::{EpisodeViews, SlotChoice};
use crate::error::{Error, Result};
use crate::geometry::GeometrySource;
use crate::imageio::Rgb8;
use crate::input::decode::FrameDecoder;
use crate::input::{EpisodeSpan, Frame};
use crate::perturb::episode_rng;
use crate::progress::Progress;
use nalgebra::Matrix4;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::collections::BTreeSet;
use std::ops::Range;

/// The `episode_views` records of the episodes with a frame in `range` (a shard's) whose
/// metadata fits the header: a frame failing `metadata too large` has not paid for its
/// episode's record (`HeaderBudget`), so it does not bring one.
pub(crate) fn records_of(plan: &Plan<'_>, range: &Range<usize>) -> Vec<EpisodeViews> {
    episodes_in(&plan.episodes, range)
        .iter()
        .filter(|e| {
            (e.frames.start.max(range.start)..e.frames.end.min(range.end))
                .any(|i| !plan.header.oversize.contains(&i))
        })
        .filter_map(|e| {
            plan.choices.get(&e.episode).map(|slots| EpisodeViews {
                episode: e.episode.clone(),
                slots: slots.iter().map(|s| s.choice).collect(),
            })
        })
        .collect()
}

/// The frames whose files a run reads: those of the shards `todo`, and per episode all the
/// episode's frames.
pub(crate) fn frames_read<'p>(plan: &'p Plan<'_>, todo: &[usize]) -> Vec<&'p Frame> {
    let mut ranges: Vec<Range<usize>> = Vec::new();
    for &s in todo {
        let r = whole_episodes(&plan.episodes, plan.layout.frames(s));
        match ranges.last_mut() {
            Some(last) if r.start <= last.end => last.end = last.end.max(r.end),
            _ => ranges.push(r),
        }
    }
    ranges.into_iter().flat_map(|r| plan.frames_at(r)).collect()
}

/// One slot's search.
struct Slot {
    rng: ChaCha8Rng,
    /// The attempts drawn so far, in order.
    drawn: Vec<Matrix4<f64>>,
    /// The largest minimum coverage so far and its attempt.
    best: Option<(f32, u32)>,
    kept: Option<SlotChoice>,
}

impl Slot {
    fn draw_to(&mut self, n: u32, plan: &Plan<'_>) {
        while self.drawn.len() < n as usize {
            self.drawn.push(plan.config.bounds.sample(&mut self.rng));
        }
    }
}

/// The f64 whose shortest decimal is the f32's (so the record reads `0.8123`).
fn short(x: f32) -> f64 {
    x.to_string().parse().unwrap_or(f64::from(x))
}

/// A candidate of one round: (slot, attempt, ΔT).
type Candidate = (usize, u32, Matrix4<f64>);

/// Chooses the ΔT of every slot of every episode with a frame in the shards `todo` (module
/// doc, "Behaviour"); per frame it chooses nothing.
pub(crate) fn choose(
    plan: &Plan<'_>,
    todo: &[usize],
    geometry: &dyn GeometrySource,
    progress: &dyn Progress,
) -> Result<Choices> {
    let mut wanted: BTreeSet<usize> = BTreeSet::new();
    for &s in todo {
        let r = plan.layout.frames(s);
        let a = plan.episodes.partition_point(|e| e.frames.end <= r.start);
        wanted.extend(a..a + episodes_in(&plan.episodes, &r).len());
    }
    let wanted: Vec<&EpisodeSpan> = wanted.into_iter().map(|i| &plan.episodes[i]).collect();
    let cfg = &plan.config;
    let mut slots: Vec<Vec<Slot>> = wanted
        .iter()
        .map(|e| {
            (0..cfg.views)
                .map(|k| Slot {
                    rng: episode_rng(cfg.seed, &e.episode, k),
                    drawn: Vec::new(),
                    best: None,
                    kept: None,
                })
                .collect()
        })
        .collect();
    let (mut lo, mut width) = (0u32, 1u32);
    while lo < cfg.max_attempts {
        let hi = lo.saturating_add(width).min(cfg.max_attempts);
        let active: Vec<usize> = (0..wanted.len())
            .filter(|&i| slots[i].iter().any(|s| s.kept.is_none()))
            .collect();
        if active.is_empty() {
            break;
        }
        // Per active episode: its unsettled slots' attempts lo..hi, in order.
        let cands: Vec<Vec<Candidate>> = active
            .iter()
            .map(|&i| round_candidates(plan, &mut slots[i], lo..hi))
            .collect();
        progress.note(&format!(
            "episode cameras: attempts {lo}..{hi} of {} slots in {} episodes",
            cands.iter().map(Vec::len).sum::<usize>() / (hi - lo) as usize,
            active.len()
        ));
        let eps: Vec<&EpisodeSpan> = active.iter().map(|&i| wanted[i]).collect();
        let deltas: Vec<Vec<Matrix4<f64>>> = cands
            .iter()
            .map(|c| c.iter().map(|x| x.2).collect())
            .collect();
        let (mins, evaluated) = evaluate(plan, geometry, &eps, &deltas)?;
        for (j, &i) in active.iter().enumerate() {
            let last = hi == cfg.max_attempts;
            settle(
                &mut slots[i],
                &cands[j],
                &mins[j],
                evaluated[j],
                cfg.min_coverage,
                last,
            );
        }
        lo = hi;
        width = width.saturating_mul(2);
    }
    wanted
        .iter()
        .zip(slots)
        .map(|(e, slots)| Ok((e.episode.clone(), kept_views(&e.episode, slots)?)))
        .collect()
}

/// The candidates of attempts `round` of the slots not yet settled, drawn as needed.
fn round_candidates(plan: &Plan<'_>, slots: &mut [Slot], round: Range<u32>) -> Vec<Candidate> {
    let mut c = Vec::new();
    for (k, s) in slots.iter_mut().enumerate() {
        if s.kept.is_none() {
            s.draw_to(round.end, plan);
            c.extend(round.clone().map(|a| (k, a, s.drawn[a as usize])));
        }
    }
    c
}

/// Settles what one round decided for one episode's slots: per slot the first candidate
/// reaching `min_coverage`, else its best so far, kept when `last` (the attempts ran out). An
/// episode without evaluated frames keeps attempt 0.
fn settle(
    slots: &mut [Slot],
    cands: &[Candidate],
    mins: &[f32],
    evaluated: usize,
    min_coverage: f64,
    last: bool,
) {
    if evaluated == 0 {
        for s in slots.iter_mut() {
            s.kept = Some(SlotChoice {
                attempt: 0,
                reached: false,
                min_coverage: None,
            });
        }
        return;
    }
    for (&(k, a, _), &m) in cands.iter().zip(mins) {
        let s = &mut slots[k];
        if s.kept.is_some() {
            continue; // an earlier attempt of this round was kept
        }
        if f64::from(m) >= min_coverage {
            s.kept = Some(SlotChoice {
                attempt: a,
                reached: true,
                min_coverage: Some(short(m)),
            });
        } else if s.best.is_none_or(|(b, _)| m > b) {
            s.best = Some((m, a));
        }
    }
    if last {
        for s in slots.iter_mut().filter(|s| s.kept.is_none()) {
            let (m, a) = s.best.unwrap_or((0.0, 0));
            s.kept = Some(SlotChoice {
                attempt: a,
                reached: false,
                min_coverage: Some(short(m)),
            });
        }
    }
}

/// The settled slots of one episode as the ΔTs the frames get.
fn kept_views(episode: &str, slots: Vec<Slot>) -> Result<Vec<SlotView>> {
    slots
        .into_iter()
        .map(|s| {
            let choice = s.kept.ok_or_else(|| {
                Error::Internal(format!("episode {episode}: a slot was not settled"))
            })?;
            let cam_k_from_cam = *s
                .drawn
                .get(choice.attempt as usize)
                .ok_or_else(|| Error::Internal(format!("episode {episode}: attempt not drawn")))?;
            Ok(SlotView {
                cam_k_from_cam,
                choice,
            })
        })
        .collect()
}

/// One pass over the frames of `episodes`: for episode j, each candidate of `deltas[j]`'s
/// smallest coverage over the episode's evaluated frames, and how many frames were evaluated.
fn evaluate(
    plan: &Plan<'_>,
    geometry: &dyn GeometrySource,
    episodes: &[&EpisodeSpan],
    deltas: &[Vec<Matrix4<f64>>],
) -> Result<(Vec<Vec<f32>>, Vec<usize>)> {
    let frames: Vec<(&Frame, usize)> = episodes
        .iter()
        .enumerate()
        .flat_map(|(j, e)| {
            plan.frames_at(e.frames.clone())
                .iter()
                .filter(|f| !plan.header.oversize.contains(&f.index))
                .map(move |f| (f, j))
        })
        .collect();
    let mut mins: Vec<Vec<f32>> = deltas
        .iter()
        .map(|d| vec![f32::INFINITY; d.len()])
        .collect();
    let mut evaluated = vec![0usize; episodes.len()];
    let pool = plan.budget.worker_pool()?;
    let mut decoder = FrameDecoder::new();
    for chunk in frames.chunks(plan.budget.geometry_chunk) {
        let images: Vec<Rgb8> = chunk
            .iter()
            .map(|(f, _)| decoder.decode(f))
            .collect::<Result<_>>()?;
        let items: Vec<(&Frame, &Rgb8)> = chunk.iter().map(|(f, _)| *f).zip(&images).collect();
        let depths = geometry.metric_depth_batch(&items, (plan.out_w, plan.out_h))?;
        drop(items);
        let prepared: Vec<Prepared> = images
            .into_iter()
            .zip(depths)
            .map(|(image, depth)| Prepared { image, depth })
            .collect();
        let covs: Vec<Option<Vec<f32>>> = pool.install(|| {
            chunk
                .par_iter()
                .zip(prepared.into_par_iter())
                .map(|(&(f, j), p)| frame_coverages(plan, f, p, &deltas[j]))
                .collect::<Result<_>>()
        })?;
        for (&(_, j), c) in chunk.iter().zip(covs) {
            if let Some(c) = c {
                evaluated[j] += 1;
                for (m, x) in mins[j].iter_mut().zip(c) {
                    *m = m.min(x);
                }
            }
        }
    }
    Ok((mins, evaluated))
}

/// The coverage of each ΔT on one frame (`None`: the frame has no geometry), rendered `views`
/// at a time so that a frame holds at most that many candidate buffers.
fn frame_coverages(
    plan: &Plan<'_>,
    frame: &Frame,
    prepared: Prepared,
    deltas: &[Matrix4<f64>],
) -> Result<Option<Vec<f32>>> {
    let Some(surface) = frame_surface(plan, frame, prepared)? else {
        return Ok(None);
    };
    let mut spare = Vec::new();
    let mut out = Vec::with_capacity(deltas.len());
    for batch in deltas.chunks(plan.config.views as usize) {
        let rendered = render_candidates(
            plan,
            &surface.cloud,
            &surface.k_out,
            batch.to_vec(),
            &mut spare,
        )?;
        for c in rendered {
            out.push(c.coverage);
            spare.push(c.buffers);
        }
    }
    for b in spare {
        plan.buffers.recycle_view(b);
    }
    Ok(Some(out))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::spans::widen;

    fn span(e: &str, r: Range<usize>) -> EpisodeSpan {
        EpisodeSpan {
            episode: e.into(),
            frames: r,
        }
    }

    #[test]
    fn windows_widen_to_whole_episodes() {
        let spans = vec![span("a", 0..3), span("b", 3..6), span("c", 6..9)];
        let (w, kept) = widen(spans.clone(), 2..4);
        assert_eq!(w, 0..6);
        assert_eq!(kept, spans[..2].to_vec());
        assert_eq!(widen(spans.clone(), 3..6).0, 3..6);
        assert_eq!(widen(spans.clone(), 5..9).0, 3..9);
        assert!(widen(spans.clone(), 4..4).1.is_empty());
        assert_eq!(whole_episodes(&spans, 4..5), 3..6);
        assert_eq!(whole_episodes(&spans, 2..7), 0..9);
        assert_eq!(whole_episodes(&[], 2..7), 2..7);
        assert_eq!(episodes_in(&spans, &(2..4)).len(), 2);
        assert_eq!(episodes_in(&spans, &(3..6)), &spans[1..2]);
    }

    fn slot() -> Slot {
        Slot {
            rng: episode_rng(0, "e", 0),
            drawn: Vec::new(),
            best: None,
            kept: None,
        }
    }

    #[test]
    fn the_first_attempt_reaching_the_minimum_wins_else_the_best() {
        let d = Matrix4::identity();
        // Slot 0: attempt 2 is the first to reach 0.6 (attempt 3 too). Slot 1: none does.
        let mut slots = vec![slot(), slot()];
        let cands: Vec<Candidate> = vec![(0, 1, d), (0, 2, d), (0, 3, d), (1, 1, d), (1, 2, d)];
        settle(
            &mut slots,
            &cands,
            &[0.5, 0.7, 0.9, 0.4, 0.4],
            3,
            0.6,
            false,
        );
        assert_eq!(
            slots[0].kept.map(|c| (c.attempt, c.reached)),
            Some((2, true))
        );
        assert!(slots[1].kept.is_none());
        assert_eq!(slots[1].best, Some((0.4, 1)), "the first on a tie");
        settle(&mut slots, &[(1, 3, d)], &[0.55], 3, 0.6, true);
        let c = slots[1].kept.unwrap();
        assert_eq!(
            (c.attempt, c.reached, c.min_coverage),
            (3, false, Some(0.55))
        );
        // No frame evaluated: attempt 0, nothing measured.
        let mut none = vec![slot()];
        settle(&mut none, &[(0, 0, d)], &[f32::INFINITY], 0, 0.6, false);
        assert_eq!(none[0].kept.unwrap().min_coverage, None);
    }
}
