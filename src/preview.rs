//! `preview`: the paper's view-bank figure as a contact sheet. Per frame one row: the original
//! image, then its K synthesized views, each tile labelled with its coverage, |t| (cm) and
//! rotation angle (°) of `cam_k_from_cam`; pixels no point reached (mask 0) are painted
//! [`HOLE_RGB`]; optionally a row of the masks (white = hit) under each frame.
//!
//! Layout (all sizes in pixels of the sheet, tiles at the bank's size × `scale`):
//! [`PAD`] around and between tiles; above each frame's row one text line with the frame id;
//! above each tile two text lines ([`LINE`] each). Text is drawn with the public-domain
//! 8×8 `font8x8` glyphs.

use crate::bank::index::BankIndex;
use crate::bank::reader::read_index;
use crate::error::{Error, Result};
use crate::imageio::Rgb8;
use crate::transform::{rotation_angle_deg, rotation_of, translation_of};
use nalgebra::Matrix4;
use std::path::Path;

/// Colour of holes (pixels of a view that no point reached).
pub const HOLE_RGB: [u8; 3] = [255, 0, 255];
/// Sheet background.
pub const BACKGROUND_RGB: [u8; 3] = [24, 24, 24];
/// Text colour.
pub const TEXT_RGB: [u8; 3] = [235, 235, 235];
/// Padding around and between tiles, pixels.
pub const PAD: u32 = 4;
/// Height of one text line, pixels (8×8 glyphs and a gap).
pub const LINE: u32 = 10;

/// Which frames, and how.
#[derive(Clone, Debug, PartialEq)]
pub struct PreviewOptions {
    /// The first frame: its id, or `None` to use `index`.
    pub frame_id: Option<String>,
    /// The first frame's position among the bank's written frames (0-based).
    pub index: usize,
    /// Frames to stack (from the first one on).
    pub frames: usize,
    /// Add a row of masks under each frame's row.
    pub masks: bool,
    /// Integer upscale of each tile (1 = the bank's size).
    pub scale: u32,
}

impl Default for PreviewOptions {
    fn default() -> Self {
        PreviewOptions {
            frame_id: None,
            index: 0,
            frames: 1,
            masks: false,
            scale: 1,
        }
    }
}

/// Where tile `(row, col)` of frame row `f` starts on the sheet; the geometry of the sheet.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SheetLayout {
    /// Tile width on the sheet, pixels.
    pub tile_w: u32,
    /// Tile height on the sheet, pixels.
    pub tile_h: u32,
    /// Tiles per row (1 + K).
    pub columns: u32,
    /// Rows of tiles per frame (1, or 2 with masks).
    pub rows_per_frame: u32,
    /// Frames stacked.
    pub frames: u32,
}

impl SheetLayout {
    /// Height of one frame's block: id line, then per tile row two label lines and the tile.
    fn block_h(&self) -> u32 {
        LINE + self.rows_per_frame * (2 * LINE + self.tile_h + PAD)
    }

    /// Sheet width, pixels.
    pub fn width(&self) -> u32 {
        PAD + self.columns * (self.tile_w + PAD)
    }

    /// Sheet height, pixels.
    pub fn height(&self) -> u32 {
        PAD + self.frames * self.block_h()
    }

    /// Top-left pixel of tile `column` in tile row `row` of frame `frame`.
    pub fn tile_origin(&self, frame: u32, row: u32, column: u32) -> (u32, u32) {
        let x = PAD + column * (self.tile_w + PAD);
        let y =
            PAD + frame * self.block_h() + LINE + row * (2 * LINE + self.tile_h + PAD) + 2 * LINE;
        (x, y)
    }
}

/// One frame's data for the sheet.
struct FrameTiles {
    id: String,
    source: Vec<u8>,
    views: Vec<Vec<u8>>,
    masks: Vec<Vec<u8>>,
    coverage: Vec<f32>,
    cam_k_from_cam: Vec<Matrix4<f64>>,
}

/// Renders the contact sheet of `bank` and returns it with its layout.
pub fn render_sheet(bank: &Path, opts: &PreviewOptions) -> Result<(Rgb8, SheetLayout)> {
    let index = read_index(bank)?;
    let (w, h, k) = (index.width, index.height, index.views);
    let first = match &opts.frame_id {
        Some(id) => find_frame(bank, &index, id)?,
        None => opts.index,
    };
    if first >= index.frames_written {
        return Err(Error::Config(format!(
            "--index {first} is past the bank's {} written frames",
            index.frames_written
        )));
    }
    let count = opts.frames.max(1).min(index.frames_written - first);
    let scale = opts.scale.max(1);
    let layout = SheetLayout {
        tile_w: w * scale,
        tile_h: h * scale,
        columns: 1 + k,
        rows_per_frame: if opts.masks { 2 } else { 1 },
        frames: count as u32,
    };
    let mut sheet = Rgb8 {
        width: layout.width(),
        height: layout.height(),
        data: BACKGROUND_RGB.repeat(layout.width() as usize * layout.height() as usize),
    };
    for f in 0..count {
        let tiles = read_frame(bank, first + f)?;
        draw_frame(&mut sheet, &layout, f as u32, &tiles, (w, h), scale);
    }
    Ok((sheet, layout))
}

fn draw_frame(
    sheet: &mut Rgb8,
    layout: &SheetLayout,
    f: u32,
    t: &FrameTiles,
    size: (u32, u32),
    scale: u32,
) {
    let (x0, y0) = layout.tile_origin(f, 0, 0);
    draw_text(sheet, x0, y0 - 3 * LINE, &t.id);
    draw_text(sheet, x0, y0 - 2 * LINE, "original");
    blit(sheet, x0, y0, &t.source, None, size, scale);
    for (v, view) in t.views.iter().enumerate() {
        let (x, y) = layout.tile_origin(f, 0, v as u32 + 1);
        let m = t.cam_k_from_cam[v];
        let t_cm = translation_of(&m).norm() * 100.0;
        let deg = rotation_angle_deg(&rotation_of(&m));
        draw_text(
            sheet,
            x,
            y - 2 * LINE,
            &format!("#{} {:.0}%", v + 1, t.coverage[v] * 100.0),
        );
        draw_text(sheet, x, y - LINE, &format!("{t_cm:.1}cm {deg:.1}°"));
        blit(sheet, x, y, view, Some(&t.masks[v]), size, scale);
        if layout.rows_per_frame == 2 {
            let (mx, my) = layout.tile_origin(f, 1, v as u32 + 1);
            draw_text(sheet, mx, my - LINE, "mask");
            let rgb: Vec<u8> = t.masks[v].iter().flat_map(|&b| [b * 255; 3]).collect();
            blit(sheet, mx, my, &rgb, None, size, scale);
        }
    }
}

/// Copies an RGB8 tile of `size` onto the sheet at `(x, y)`, each pixel `scale`×`scale`;
/// pixels with mask 0 become [`HOLE_RGB`].
fn blit(
    sheet: &mut Rgb8,
    x: u32,
    y: u32,
    rgb: &[u8],
    mask: Option<&[u8]>,
    size: (u32, u32),
    scale: u32,
) {
    let (w, h) = size;
    for r in 0..h * scale {
        for c in 0..w * scale {
            let p = ((r / scale) * w + c / scale) as usize;
            let px = match mask {
                Some(m) if m[p] == 0 => HOLE_RGB,
                _ => [rgb[3 * p], rgb[3 * p + 1], rgb[3 * p + 2]],
            };
            put(sheet, x + c, y + r, px);
        }
    }
}

fn put(sheet: &mut Rgb8, x: u32, y: u32, px: [u8; 3]) {
    if x < sheet.width && y < sheet.height {
        let i = 3 * (y as usize * sheet.width as usize + x as usize);
        sheet.data[i..i + 3].copy_from_slice(&px);
    }
}

/// Draws `text` with its top-left at `(x, y)`, clipped to the sheet; characters without a
/// glyph are drawn as `?`.
fn draw_text(sheet: &mut Rgb8, x: u32, y: u32, text: &str) {
    for (i, ch) in text.chars().enumerate() {
        let glyph = match ch {
            c if (c as u32) < 128 => font8x8::legacy::BASIC_LEGACY[c as usize],
            '°' => font8x8::legacy::LATIN_LEGACY[16],
            _ => font8x8::legacy::BASIC_LEGACY[b'?' as usize],
        };
        for (row, bits) in glyph.iter().enumerate() {
            for col in 0..8 {
                if bits & (1 << col) != 0 {
                    put(sheet, x + 8 * i as u32 + col, y + row as u32, TEXT_RGB);
                }
            }
        }
    }
}

fn find_frame(bank: &Path, index: &BankIndex, id: &str) -> Result<usize> {
    let mut before = 0;
    for e in &index.shards {
        let shard = crate::bank::reader::ShardFile::open_header(&bank.join(&e.file))?;
        if let Some(p) = shard.frame_ids()?.iter().position(|x| x == id) {
            return Ok(before + p);
        }
        before += e.frames;
    }
    Err(Error::Config(format!(
        "no frame `{id}` in the bank {} (see `viewbank inspect`)",
        bank.display()
    )))
}

fn read_frame(bank: &Path, i: usize) -> Result<FrameTiles> {
    let mut frames = crate::bank::BankFrames::open(bank)?;
    frames.skip_to(i);
    let f = frames
        .next()
        .ok_or_else(|| Error::Internal(format!("frame {i} has no shard")))??;
    Ok(FrameTiles {
        id: f.id,
        source: f.record.source_image,
        views: f.record.views,
        masks: f.record.masks,
        coverage: f.record.coverage,
        cam_k_from_cam: f.record.cam_k_from_cam,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_places_tiles_inside_the_sheet_without_overlap() {
        let l = SheetLayout {
            tile_w: 96,
            tile_h: 72,
            columns: 4,
            rows_per_frame: 2,
            frames: 3,
        };
        let mut boxes = Vec::new();
        for f in 0..3 {
            for r in 0..2 {
                for c in 0..4 {
                    let (x, y) = l.tile_origin(f, r, c);
                    assert!(x + 96 <= l.width() && y + 72 <= l.height());
                    boxes.push((x, y));
                }
            }
        }
        for (i, a) in boxes.iter().enumerate() {
            for b in &boxes[i + 1..] {
                assert!(
                    a.0.abs_diff(b.0) >= 96 || a.1.abs_diff(b.1) >= 72,
                    "{a:?} {b:?}"
                );
            }
        }
    }

    #[test]
    fn text_is_drawn_and_clipped() {
        let mut s = Rgb8 {
            width: 20,
            height: 9,
            data: vec![0; 20 * 9 * 3],
        };
        draw_text(&mut s, 0, 0, "1°x");
        assert!(s.data.chunks(3).any(|p| p == TEXT_RGB));
    }
}
