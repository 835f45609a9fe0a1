//! `viewbank preview`.

use super::EXIT_OK;
use anyhow::Context;
use clap::Args;
use std::path::PathBuf;
use viewbank::preview::{PreviewOptions, render_sheet};

/// Draw a contact sheet of a bank as a PNG: per frame the original image and its K
/// synthesized views, each labelled with its coverage, |t| (cm) and rotation angle (°) of
/// cam_k_from_cam; holes (pixels no point reached) in magenta.
///
/// Example: viewbank preview bank --frames 3 --masks --out sheet.png
#[derive(Args, Debug)]
pub struct PreviewArgs {
    /// Bank directory (with index.json).
    pub bank: PathBuf,
    /// PNG file to write (written to a temporary name, then renamed); not a directory, and in
    /// a directory that exists.
    #[arg(long)]
    pub out: PathBuf,
    /// The first frame, by id (as `viewbank inspect` and the shards list them).
    #[arg(long, value_name = "ID", conflicts_with = "index")]
    pub frame: Option<String>,
    /// The first frame, by position among the bank's written frames (0-based).
    #[arg(long, value_name = "N", default_value_t = 0)]
    pub index: usize,
    /// Frames to stack, from the first one on (at least 1).
    #[arg(long, value_name = "N", default_value_t = 1)]
    pub frames: usize,
    /// Add a row with each view's validity mask (white = a point reached the pixel).
    #[arg(long)]
    pub masks: bool,
    /// Integer upscale of every tile (1 = the bank's size).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=16))]
    pub scale: u32,
    /// No summary line.
    #[arg(long, short)]
    pub quiet: bool,
}

impl PreviewArgs {
    /// Runs the subcommand.
    pub fn run(self) -> anyhow::Result<u8> {
        let (dir, name) = self.check()?;
        let opts = PreviewOptions {
            frame_id: self.frame.clone(),
            index: self.index,
            frames: self.frames,
            masks: self.masks,
            scale: self.scale,
        };
        let (sheet, layout) = render_sheet(&self.bank, &opts)
            .with_context(|| format!("previewing {}", self.bank.display()))?;
        let img = image::RgbImage::from_raw(sheet.width, sheet.height, sheet.data)
            .context("sheet buffer has the wrong size")?;
        let mut png = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
            .context("encoding the sheet as PNG")?;
        viewbank::fsio::write_atomic(&dir, &name, &png)?;
        if !self.quiet {
            eprintln!(
                "viewbank: wrote {} ({}x{} px: {} frame(s) × {} tiles)",
                self.out.display(),
                sheet.width,
                sheet.height,
                layout.frames,
                layout.columns
            );
        }
        Ok(EXIT_OK)
    }

    /// The arguments, checked before anything is read or rendered (usage errors): `--frames`
    /// at least 1, and `--out` a file name (not an existing directory, not ending in `/`) in a
    /// directory that exists. Returns that directory and the file name.
    fn check(&self) -> anyhow::Result<(PathBuf, String)> {
        let usage = |msg: String| anyhow::Error::new(viewbank::Error::Config(msg));
        if self.frames == 0 {
            return Err(usage("--frames must be at least 1".into()));
        }
        let out = self.out.display();
        let ends_in_slash = self.out.as_os_str().as_encoded_bytes().ends_with(b"/");
        if ends_in_slash || self.out.is_dir() {
            return Err(usage(format!(
                "--out {out} is a directory; give the PNG file to write (e.g. {}/sheet.png)",
                out.to_string().trim_end_matches('/')
            )));
        }
        let name = match self.out.file_name() {
            Some(n) => n.to_string_lossy().into_owned(),
            None => return Err(usage(format!("--out {out} names no file"))),
        };
        let dir = match self.out.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        if !dir.is_dir() {
            return Err(usage(format!(
                "--out {out}: the directory {} does not exist",
                dir.display()
            )));
        }
        Ok((dir, name))
    }
}
