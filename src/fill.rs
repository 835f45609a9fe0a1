//! Hole filling for rendered views (`generate --fill-holes push-pull`, docs/FORMAT.md "Filled
//! holes"): the pixels no surface reached — disocclusions, borders the source camera never
//! saw — get colours from the valid pixels around them instead of black, so that the shape of
//! the holes stops telling a synthesized view from a real one (issue #26). The view's mask is
//! left as it was: it still says which pixels were seen and which were filled.
//!
//! **Push-pull** (Gortler et al., "The Lumigraph", 1996; Grossman & Dally 1998): *pull*
//! builds a pyramid whose level l+1 pixel is the weighted mean of its 2×2 children, with
//! weight `min(1, Σ children's weights)` (a valid pixel weighs 1, a hole 0); *push* goes back
//! down, giving each pixel `w·own + (1 − w)·parent` (its parent's filled value). Valid pixels
//! keep their colour exactly; holes get a smooth blend of what surrounds them, wider holes
//! from coarser levels. Deterministic (fixed order, f32), O(pixels).

/// How holes are filled.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FillHoles {
    /// Push-pull interpolation (see the module doc).
    PushPull,
}

impl FillHoles {
    /// The method's name as the CLI and the config spell it.
    pub fn name(self) -> &'static str {
        match self {
            FillHoles::PushPull => "push-pull",
        }
    }
}

/// One pyramid level: premultiplied colour sums and weights.
struct Level {
    w: usize,
    h: usize,
    /// `[h·w·3]` colour (not premultiplied once normalized).
    rgb: Vec<f32>,
    /// `[h·w]` weights in [0, 1].
    weight: Vec<f32>,
}

/// Fills the pixels of `rgb` (RGB8 `[height, width, 3]`) whose `mask` is 0, in place, by
/// push-pull. A view with no valid pixel is left as it is (black).
pub fn push_pull(rgb: &mut [u8], mask: &[u8], width: usize, height: usize) {
    let n = width * height;
    if n == 0 || rgb.len() < 3 * n || mask.len() < n {
        return;
    }
    if mask[..n].iter().all(|&m| m != 0) || mask[..n].iter().all(|&m| m == 0) {
        return;
    }
    let mut levels = vec![Level {
        w: width,
        h: height,
        rgb: rgb[..3 * n].iter().map(|&v| f32::from(v)).collect(),
        weight: mask[..n]
            .iter()
            .map(|&m| f32::from(u8::from(m != 0)))
            .collect(),
    }];
    // Pull: down to 1×1.
    while let Some(l) = levels.last().filter(|l| l.w > 1 || l.h > 1) {
        let (w2, h2) = (l.w.div_ceil(2), l.h.div_ceil(2));
        let mut next = Level {
            w: w2,
            h: h2,
            rgb: vec![0.0; w2 * h2 * 3],
            weight: vec![0.0; w2 * h2],
        };
        for y in 0..h2 {
            for x in 0..w2 {
                let (mut sum, mut acc) = (0.0f32, [0.0f32; 3]);
                for (dy, dx) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                    let (cy, cx) = (2 * y + dy, 2 * x + dx);
                    if cy >= l.h || cx >= l.w {
                        continue;
                    }
                    let i = cy * l.w + cx;
                    let wt = l.weight[i];
                    sum += wt;
                    for (a, &v) in acc.iter_mut().zip(&l.rgb[3 * i..3 * i + 3]) {
                        *a += wt * v;
                    }
                }
                let j = y * w2 + x;
                if sum > 0.0 {
                    for (o, a) in next.rgb[3 * j..3 * j + 3].iter_mut().zip(acc) {
                        *o = a / sum;
                    }
                }
                next.weight[j] = sum.min(1.0);
            }
        }
        levels.push(next);
    }
    // Push: from the coarsest level back up, filling with the parent's filled colour.
    for l in (0..levels.len() - 1).rev() {
        let (upper, lower) = levels.split_at_mut(l + 1);
        let (child, parent) = (&mut upper[l], &lower[0]);
        for y in 0..child.h {
            for x in 0..child.w {
                let i = y * child.w + x;
                let wt = child.weight[i];
                if wt >= 1.0 {
                    continue;
                }
                let j = (y / 2) * parent.w + x / 2;
                for c in 0..3 {
                    child.rgb[3 * i + c] =
                        wt * child.rgb[3 * i + c] + (1.0 - wt) * parent.rgb[3 * j + c];
                }
            }
        }
    }
    for (p, &m) in mask[..n].iter().enumerate() {
        if m == 0 {
            for c in 0..3 {
                rgb[3 * p + c] = levels[0].rgb[3 * p + c].round().clamp(0.0, 255.0) as u8;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn a_hole_in_a_flat_colour_gets_that_colour_and_valid_pixels_stay() {
        let (w, h) = (9, 7);
        let mut rgb = vec![0u8; w * h * 3];
        let mut mask = vec![1u8; w * h];
        for p in 0..w * h {
            rgb[3 * p..3 * p + 3].copy_from_slice(&[200, 40, 90]);
        }
        for y in 2..5 {
            for x in 3..7 {
                mask[y * w + x] = 0;
                rgb[3 * (y * w + x)..3 * (y * w + x) + 3].copy_from_slice(&[0, 0, 0]);
            }
        }
        push_pull(&mut rgb, &mask, w, h);
        for px in rgb.chunks(3) {
            assert_eq!(px, [200, 40, 90]);
        }
    }

    #[test]
    fn a_hole_between_two_colours_blends_them_and_is_deterministic() {
        // Left half red, right half blue, a hole column in the middle.
        let (w, h) = (16, 8);
        let mut rgb = vec![0u8; w * h * 3];
        let mut mask = vec![1u8; w * h];
        for y in 0..h {
            for x in 0..w {
                let p = y * w + x;
                let colour = if x < 8 { [255, 0, 0] } else { [0, 0, 255] };
                rgb[3 * p..3 * p + 3].copy_from_slice(&colour);
                if (7..9).contains(&x) {
                    mask[p] = 0;
                    rgb[3 * p..3 * p + 3].copy_from_slice(&[0, 0, 0]);
                }
            }
        }
        let before = rgb.clone();
        let mut again = rgb.clone();
        push_pull(&mut rgb, &mask, w, h);
        push_pull(&mut again, &mask, w, h);
        assert_eq!(rgb, again);
        for y in 0..h {
            for x in 0..w {
                let p = y * w + x;
                let px = &rgb[3 * p..3 * p + 3];
                if mask[p] != 0 {
                    assert_eq!(px, &before[3 * p..3 * p + 3]);
                } else {
                    // A mix of the neighbours, never black, never green.
                    assert!(
                        u32::from(px[0]) + u32::from(px[2]) >= 200,
                        "{px:?} at {x},{y}"
                    );
                    assert_eq!(px[1], 0);
                }
            }
        }
    }

    #[test]
    fn empty_and_full_views_are_left_alone() {
        let mut rgb = vec![7u8; 4 * 3 * 3];
        push_pull(&mut rgb, &[0u8; 12], 4, 3);
        assert!(rgb.iter().all(|&v| v == 7));
        push_pull(&mut rgb, &[1u8; 12], 4, 3);
        assert!(rgb.iter().all(|&v| v == 7));
        push_pull(&mut [], &[], 0, 0);
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 64, failure_persistence: None, ..ProptestConfig::default() })]
        /// Any mask: valid pixels unchanged; with a valid pixel, every hole gets a colour
        /// within the valid pixels' range per channel.
        #[test]
        fn fills_within_the_valid_colours(w in 1usize..24, h in 1usize..24, seed in any::<u64>()) {
            let n = w * h;
            let mut s = seed | 1;
            let mut next = || { s ^= s << 13; s ^= s >> 7; s ^= s << 17; s };
            let mask: Vec<u8> = (0..n).map(|_| u8::from(next() % 3 == 0)).collect();
            let rgb0: Vec<u8> = (0..3 * n).map(|i| if mask[i / 3] != 0 { (next() % 256) as u8 } else { 0 }).collect();
            let mut rgb = rgb0.clone();
            push_pull(&mut rgb, &mask, w, h);
            let valid: Vec<usize> = (0..n).filter(|&p| mask[p] != 0).collect();
            for p in 0..n {
                if mask[p] != 0 {
                    prop_assert_eq!(&rgb[3 * p..3 * p + 3], &rgb0[3 * p..3 * p + 3]);
                } else if !valid.is_empty() {
                    for c in 0..3 {
                        let lo = valid.iter().map(|&q| rgb0[3 * q + c]).min().unwrap();
                        let hi = valid.iter().map(|&q| rgb0[3 * q + c]).max().unwrap();
                        prop_assert!(rgb[3 * p + c] >= lo && rgb[3 * p + c] <= hi);
                    }
                }
            }
        }
    }
}
