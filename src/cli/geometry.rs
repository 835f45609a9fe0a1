//! `viewbank geometry`.

use super::model_args::ModelArgs;
use super::{EXIT_OK, print_json};
use anyhow::Context;
use clap::Args;
use rayon::prelude::*;
use serde::Serialize;
use std::path::PathBuf;
use viewbank::imageio::{Rgb8, read_rgb, resize_rgb};
use viewbank::input::{Dataset, Frame, dir::LoadOptions};

/// Run the MoGe-2 model on every frame and write what it saw: metric depth (.npy, metres,
/// 0 = invalid), the validity mask (PNG, 255 = valid) and a colour-mapped depth PNG (near =
/// warm, invalid = black), plus geometry.jsonl with per-frame statistics. Everything is at the
/// model's inference size, as in `generate`: the frame's size, or --model-max-side N on the
/// long side, or a fixed-shape export's own size.
///
/// Files are named NNNNN-ID.depth.npy, .mask.png and .depth.png: the frame's index, then its id
/// with characters other than ASCII letters, digits, `-` and `.` made `_`. An id of more than
/// 64 characters is cut to its first 47 and followed by `~` and 16 hex digits of the BLAKE3 of
/// the whole id, so that every name fits the file system's 255-byte limit; geometry.jsonl
/// gives each frame's id and file names.
///
/// Example: viewbank geometry fixtures/tabletop --model fixtures/models/baked_tabletop_ep0_000.onnx --out geo/
#[derive(Args, Debug)]
pub struct GeometryArgs {
    /// Dataset directory holding cameras.json and frames.jsonl.
    pub dataset: PathBuf,
    /// Output directory (created if needed).
    #[arg(long)]
    pub out: PathBuf,
    /// Resize each frame to WxH first (K scaled) and treat that as its size; the inference size
    /// rule then applies to it.
    #[arg(long, value_name = "WxH", value_parser = super::values::parse_resize)]
    pub resize: Option<(u32, u32)>,
    /// The MoGe-2 model options (`--model` etc.; clap ignores this comment on a flattened field).
    #[command(flatten)]
    pub model: ModelArgs,
    /// Worker threads for decoding and writing (0 = all cores).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// No progress output.
    #[arg(long, short)]
    pub quiet: bool,
    /// Print the per-frame statistics as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

/// Per-frame statistics.
#[derive(Serialize)]
struct FrameGeometry {
    id: String,
    frame_index: usize,
    width: u32,
    height: u32,
    valid_fraction: f64,
    shift: Option<f64>,
    depth_min_m: Option<f32>,
    depth_median_m: Option<f32>,
    depth_max_m: Option<f32>,
    depth: String,
    mask: String,
    preview: String,
}

/// Longest id part of a file-name stem, characters (see [`stem`]).
const STEM_ID_MAX: usize = 64;
/// Characters of a longer id kept before its hash.
const STEM_ID_KEPT: usize = 47;

/// A file-name stem for a frame: its index and its id with unusual characters replaced; an id
/// longer than [`STEM_ID_MAX`] is cut and followed by `~` and 16 hex digits of its BLAKE3, so
/// names stay far below the 255-byte limit of file names (documented in `--help`).
fn stem(frame: &Frame) -> String {
    let id: String = frame
        .id
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '.' {
                c
            } else {
                '_'
            }
        })
        .collect::<String>();
    if id.len() <= STEM_ID_MAX {
        return format!("{:05}-{id}", frame.index);
    }
    let hash = blake3::hash(frame.id.as_bytes()).to_hex();
    format!(
        "{:05}-{}~{}",
        frame.index,
        &id[..STEM_ID_KEPT],
        &hash.as_str()[..16]
    )
}

impl GeometryArgs {
    /// Runs the subcommand.
    pub fn run(self) -> anyhow::Result<u8> {
        let model_path =
            self.model.model.clone().ok_or_else(|| {
                viewbank::Error::Config("`geometry` needs --model PATH.onnx".into())
            })?;
        let dataset = Dataset::load(&self.dataset, LoadOptions::default())?;
        let source = self.model.load(model_path)?;
        std::fs::create_dir_all(&self.out)
            .with_context(|| format!("creating {}", self.out.display()))?;
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(self.threads)
            .build()?;
        let progress = super::progress::reporter(self.quiet);
        progress.start(dataset.frames.len() as u64);
        let mut stats = Vec::with_capacity(dataset.frames.len());
        let chunk = self.model.batch.max(2 * pool.current_num_threads());
        for frames in dataset.frames.chunks(chunk) {
            let images: Vec<anyhow::Result<Rgb8>> = pool.install(|| {
                frames
                    .par_iter()
                    .map(|f| {
                        let img = read_rgb(&f.image).map_err(|m| {
                            anyhow::anyhow!("frame {}: {m}: {}", f.id, f.image.display())
                        })?;
                        Ok(match self.resize {
                            Some((w, h)) => resize_rgb(&img, w, h),
                            None => img,
                        })
                    })
                    .collect()
            });
            let mut items = Vec::with_capacity(frames.len());
            for (f, img) in frames.iter().zip(images) {
                items.push((f, img?));
            }
            let refs: Vec<(&Frame, &Rgb8)> = items.iter().map(|(f, img)| (*f, img)).collect();
            let depths = source.depth_for_images(&refs)?;
            progress.geometry_done(frames.len() as u64);
            let written: Vec<anyhow::Result<FrameGeometry>> = pool.install(|| {
                items
                    .par_iter()
                    .zip(depths.par_iter())
                    .map(|((f, _), (depth, shift))| self.write_frame(f, depth, *shift))
                    .collect()
            });
            for w in written {
                stats.push(w?);
                progress.frame_done(0, false);
            }
        }
        progress.finish();
        let mut jsonl = String::new();
        for s in &stats {
            jsonl.push_str(&serde_json::to_string(s)?);
            jsonl.push('\n');
        }
        viewbank::bank::write_atomic(&self.out, "geometry.jsonl", jsonl.as_bytes())?;
        if self.json {
            print_json(&stats)?;
        } else if !self.quiet {
            eprintln!(
                "viewbank: wrote geometry of {} frames to {}",
                stats.len(),
                self.out.display()
            );
        }
        Ok(EXIT_OK)
    }

    fn write_frame(
        &self,
        f: &Frame,
        depth: &viewbank::imageio::DepthMap,
        shift: Option<f64>,
    ) -> anyhow::Result<FrameGeometry> {
        let stem = stem(f);
        let (w, h) = (depth.width, depth.height);
        let npy = viewbank::npy::write_f32_2d(h as usize, w as usize, &depth.depth_m);
        let names = (
            format!("{stem}.depth.npy"),
            format!("{stem}.mask.png"),
            format!("{stem}.depth.png"),
        );
        viewbank::bank::write_atomic(&self.out, &names.0, &npy)?;
        let mask: Vec<u8> = depth
            .depth_m
            .iter()
            .map(|&d| if d > 0.0 { 255 } else { 0 })
            .collect();
        viewbank::bank::write_atomic(&self.out, &names.1, &png_gray(w, h, mask)?)?;
        let mut valid: Vec<f32> = depth.depth_m.iter().copied().filter(|d| *d > 0.0).collect();
        valid.sort_by(f32::total_cmp);
        let pick = |q: f64| {
            valid
                .get(((valid.len().saturating_sub(1)) as f64 * q).round() as usize)
                .copied()
        };
        let (lo, hi) = (pick(0.02).unwrap_or(0.0), pick(0.98).unwrap_or(1.0));
        let rgb: Vec<u8> = depth
            .depth_m
            .iter()
            .flat_map(|&d| {
                if d > 0.0 {
                    turbo(1.0 - ((d - lo) / (hi - lo).max(1e-6)).clamp(0.0, 1.0))
                } else {
                    [0, 0, 0]
                }
            })
            .collect();
        viewbank::bank::write_atomic(&self.out, &names.2, &png_rgb(w, h, rgb)?)?;
        Ok(FrameGeometry {
            id: f.id.clone(),
            frame_index: f.index,
            width: w,
            height: h,
            valid_fraction: valid.len() as f64 / (f64::from(w) * f64::from(h)),
            shift,
            depth_min_m: valid.first().copied(),
            depth_median_m: pick(0.5),
            depth_max_m: valid.last().copied(),
            depth: names.0,
            mask: names.1,
            preview: names.2,
        })
    }
}

fn png_gray(w: u32, h: u32, data: Vec<u8>) -> anyhow::Result<Vec<u8>> {
    let img = image::GrayImage::from_raw(w, h, data).context("mask buffer size")?;
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png)?;
    Ok(out.into_inner())
}

fn png_rgb(w: u32, h: u32, data: Vec<u8>) -> anyhow::Result<Vec<u8>> {
    let img = image::RgbImage::from_raw(w, h, data).context("preview buffer size")?;
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png)?;
    Ok(out.into_inner())
}

/// The Turbo colour map (polynomial approximation), t in [0, 1].
fn turbo(t: f32) -> [u8; 3] {
    let t = f64::from(t);
    let r = 0.13572138
        + t * (4.61539260
            + t * (-42.66032258 + t * (132.13108234 + t * (-152.94239396 + t * 59.28637943))));
    let g = 0.09140261
        + t * (2.19418839
            + t * (4.84296658 + t * (-14.18503333 + t * (4.27729857 + t * 2.82956604))));
    let b = 0.10667330
        + t * (12.64194608
            + t * (-60.58204836 + t * (110.36276771 + t * (-89.90310912 + t * 27.34824973))));
    [r, g, b].map(|c| (c.clamp(0.0, 1.0) * 255.0).round() as u8)
}
