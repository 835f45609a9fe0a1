//! Video encoding through the `ffmpeg` command-line tool (the program of
//! [`crate::input::video::ffmpeg_program`]): raw RGB frames on a pipe in, an MP4 out, at a
//! constant frame rate, with the settings lerobot writes (docs/EXPORT.md).

use crate::error::{Error, Result};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};

/// The codec of exported videos (`--vcodec`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum VideoCodec {
    /// AV1 (libsvtav1, or libaom-av1 where that is what ffmpeg has), as lerobot writes.
    Av1,
    /// H.264 (libx264): faster to encode, larger files.
    H264,
}

impl VideoCodec {
    /// The name lerobot's `info.json` records (`video.codec`).
    pub fn info_name(self) -> &'static str {
        match self {
            VideoCodec::Av1 => "av1",
            VideoCodec::H264 => "h264",
        }
    }

    /// The ffmpeg encoders that give this codec, most preferred first.
    fn encoders(self) -> &'static [&'static str] {
        match self {
            VideoCodec::Av1 => &["libsvtav1", "libaom-av1"],
            VideoCodec::H264 => &["libx264"],
        }
    }
}

/// The ffmpeg encoder to use for `codec`: the first of its encoders that `ffmpeg -encoders`
/// lists. An error naming the encoders looked for when ffmpeg has none (or cannot run).
pub fn pick_encoder(codec: VideoCodec) -> Result<&'static str> {
    let program = crate::input::video::ffmpeg_program();
    let out = Command::new(&program)
        .args(["-hide_banner", "-encoders"])
        .stdin(Stdio::null())
        .stderr(Stdio::null())
        .output()
        .map_err(|e| Error::Export {
            msg: format!(
                "cannot run `{}` ({e}); exporting videos needs the ffmpeg command-line tool: install the Debian package `ffmpeg` or set VIEWBANK_FFMPEG",
                program.display()
            ),
        })?;
    let listing = String::from_utf8_lossy(&out.stdout);
    let has = |name: &str| {
        listing
            .lines()
            .any(|l| l.split_whitespace().nth(1) == Some(name))
    };
    codec
        .encoders()
        .iter()
        .copied()
        .find(|e| has(e))
        .ok_or_else(|| Error::Export {
            msg: format!(
                "`{}` has no {} encoder (looked for {}); install Debian's ffmpeg or pass --vcodec {}",
                program.display(),
                codec.info_name(),
                codec.encoders().join(", "),
                match codec {
                    VideoCodec::Av1 => "h264",
                    VideoCodec::H264 => "av1",
                }
            ),
        })
}

/// The constant rate factor of `encoder`.
fn crf(encoder: &str) -> &'static str {
    if encoder == "libx264" { "23" } else { "30" }
}

/// One MP4 being written: frames go to ffmpeg's stdin as raw RGB24.
pub struct Encoder {
    child: Child,
    stdin: Option<ChildStdin>,
    path: PathBuf,
    frame_bytes: usize,
    frames: u64,
}

impl Encoder {
    /// Starts ffmpeg writing `path` (W×H RGB frames at `fps`, yuv420p, GOP 2, CRF 30 for AV1
    /// as lerobot writes, 23 — x264's own default — for H.264).
    pub fn start(encoder: &str, path: &Path, width: u32, height: u32, fps: u32) -> Result<Self> {
        let program = crate::input::video::ffmpeg_program();
        let size = format!("{width}x{height}");
        let rate = fps.to_string();
        let mut cmd = Command::new(&program);
        cmd.args(["-hide_banner", "-loglevel", "error", "-nostdin", "-y"])
            .args([
                "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", &size, "-r", &rate,
            ])
            .args([
                "-i", "pipe:0", "-an", "-c:v", encoder, "-pix_fmt", "yuv420p",
            ])
            .args([
                "-g",
                "2",
                "-crf",
                crf(encoder),
                "-r",
                &rate,
                "-fps_mode",
                "cfr",
            ]);
        if encoder == "libsvtav1" {
            // Quiet, and deterministic: one thread pool size whatever the machine.
            cmd.args(["-svtav1-params", "lp=2"]);
        } else if encoder == "libaom-av1" {
            cmd.args(["-cpu-used", "8", "-row-mt", "1", "-threads", "2"]);
        } else if encoder == "libx264" {
            cmd.args(["-preset", "medium", "-threads", "2"]);
        }
        cmd.args(["-f", "mp4"]).arg(path);
        let mut child = cmd
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| Error::io("starting ffmpeg to write", path, e))?;
        let stdin = child.stdin.take();
        Ok(Encoder {
            child,
            stdin,
            path: path.to_path_buf(),
            frame_bytes: width as usize * height as usize * 3,
            frames: 0,
        })
    }

    /// Frames written so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Bytes of the file on disk so far (ffmpeg writes as it goes).
    pub fn bytes_so_far(&self) -> u64 {
        std::fs::metadata(&self.path).map(|m| m.len()).unwrap_or(0)
    }

    /// Sends one RGB24 frame.
    pub fn push(&mut self, rgb: &[u8]) -> Result<()> {
        if rgb.len() != self.frame_bytes {
            return Err(Error::Internal(format!(
                "frame of {} bytes for a video of {} bytes per frame",
                rgb.len(),
                self.frame_bytes
            )));
        }
        let Some(stdin) = self.stdin.as_mut() else {
            return Err(Error::Internal("encoder already finished".into()));
        };
        if let Err(e) = stdin.write_all(rgb) {
            let why = self.stderr_text();
            return Err(Error::Export {
                msg: format!(
                    "ffmpeg stopped while writing {} ({e}){}",
                    self.path.display(),
                    why
                ),
            });
        }
        self.frames += 1;
        Ok(())
    }

    /// Closes the pipe and waits for ffmpeg; an error (with ffmpeg's message) unless it wrote
    /// the file.
    pub fn finish(mut self) -> Result<()> {
        drop(self.stdin.take());
        let status = self
            .child
            .wait()
            .map_err(|e| Error::io("waiting for ffmpeg writing", &self.path, e))?;
        if !status.success() {
            let why = self.stderr_text();
            return Err(Error::Export {
                msg: format!(
                    "ffmpeg failed ({status}) writing {}{why}",
                    self.path.display()
                ),
            });
        }
        Ok(())
    }

    fn stderr_text(&mut self) -> String {
        let mut text = String::new();
        if let Some(mut err) = self.child.stderr.take() {
            let _ = self.child.kill();
            let _ = err.read_to_string(&mut text);
        }
        let text = text.lines().map(str::trim).collect::<Vec<_>>().join(" ");
        if text.is_empty() {
            String::new()
        } else {
            format!(": {text}")
        }
    }
}

impl Drop for Encoder {
    fn drop(&mut self) {
        if self.stdin.is_some() {
            drop(self.stdin.take());
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}
