//! Episodes as ranges of manifest positions, and the ΔTs chosen for them
//! (`--perturb-per episode`): the plain data and range arithmetic that the plan and the
//! choice (`episodes.rs`) share. Nothing here knows the plan.

use crate::bank::SlotChoice;
use crate::error::{Error, Result};
use crate::input::{Dataset, EpisodeSpan};
use nalgebra::Matrix4;
use std::collections::BTreeMap;
use std::ops::Range;

/// The ΔT one slot of an episode keeps, and what the bank records of it.
#[derive(Clone, Debug)]
pub(crate) struct SlotView {
    /// The slot's `cam_k_from_cam`.
    pub cam_k_from_cam: Matrix4<f64>,
    /// Its attempt, whether it reached the minimum coverage, and its minimum.
    pub choice: SlotChoice,
}

/// The kept slots of each chosen episode, by episode name.
pub(crate) type Choices = BTreeMap<String, Vec<SlotView>>;

/// The window widened to whole episodes, and the episodes it then holds (`spans`: every
/// episode of the dataset, in order, tiling it).
pub(crate) fn widen(
    spans: Vec<EpisodeSpan>,
    window: Range<usize>,
) -> (Range<usize>, Vec<EpisodeSpan>) {
    if window.is_empty() {
        return (window, Vec::new());
    }
    let kept: Vec<EpisodeSpan> = spans
        .into_iter()
        .filter(|e| e.frames.start < window.end && window.start < e.frames.end)
        .collect();
    let start = kept
        .first()
        .map_or(window.start, |e| e.frames.start.min(window.start));
    let end = kept
        .last()
        .map_or(window.end, |e| e.frames.end.max(window.end));
    (start..end, kept)
}

/// Every loaded frame is in the episode its span says (the formats' two answers agree).
pub(crate) fn check_loaded(dataset: &Dataset, spans: &[EpisodeSpan]) -> Result<()> {
    for e in spans {
        for i in e.frames.clone() {
            let f = dataset.frames.get(i.wrapping_sub(dataset.first_frame));
            if f.and_then(|f| f.episode.as_deref()) != Some(e.episode.as_str()) {
                return Err(Error::Internal(format!(
                    "frame {i} is not in episode {} as its span says",
                    e.episode
                )));
            }
        }
    }
    Ok(())
}

/// `range` widened to the whole episodes of its first and last frames (`range` itself per
/// frame, when `episodes` is empty).
pub(crate) fn whole_episodes(episodes: &[EpisodeSpan], range: Range<usize>) -> Range<usize> {
    if episodes.is_empty() || range.is_empty() {
        return range;
    }
    let of = |i: usize| episodes.get(episodes.partition_point(|e| e.frames.end <= i));
    let start = of(range.start).map_or(range.start, |e| e.frames.start.min(range.start));
    let end = of(range.end - 1).map_or(range.end, |e| e.frames.end.max(range.end));
    start..end
}

/// The episodes with a frame in manifest positions `range`, in order.
pub(crate) fn episodes_in<'p>(
    episodes: &'p [EpisodeSpan],
    range: &Range<usize>,
) -> &'p [EpisodeSpan] {
    let a = episodes.partition_point(|e| e.frames.end <= range.start);
    let b = episodes.partition_point(|e| e.frames.start < range.end);
    &episodes[a..b.max(a)]
}
