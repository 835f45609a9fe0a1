//! Video frames from the `ffmpeg` command-line tool (Debian package `ffmpeg`).
//!
//! One [`VideoDecoder`] is one `ffmpeg` process decoding one file once, in order, from an
//! optional start time: raw frames come over a pipe (`-f rawvideo`, `-pix_fmt rgb24` for colour
//! or `gray12le` for LeRobot's 12-bit depth, [`VideoPixels`]), and each
//! frame's presentation time from the `showinfo` filter's log on stderr (integer `pts` in the
//! stream's time base, so no precision is lost to printing). `-copyts` keeps the file's own
//! timestamps, so a frame's time is the one LeRobot's decoders compare with
//! (`from_timestamp + timestamp`). Frames are never seeked one by one: a run asks for
//! increasing times and the decoder reads forward to each.

use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdout, Command, Stdio};
use std::sync::mpsc::{Receiver, channel};

/// LeRobot's timestamp tolerance, seconds (a video frame matches a row within it).
pub const TOLERANCE_S: f64 = 1e-4;

/// The program run to decode videos (`VIEWBANK_FFMPEG` overrides it, for tests and odd installs).
pub fn ffmpeg_program() -> PathBuf {
    std::env::var_os("VIEWBANK_FFMPEG")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("ffmpeg"))
}

/// `ffmpeg -version`'s first line, or why it cannot be run (naming the Debian package).
pub fn ffmpeg_version() -> Result<String, String> {
    let program = ffmpeg_program();
    let out = Command::new(&program)
        .arg("-version")
        .stdin(Stdio::null())
        .output()
        .map_err(|e| missing_ffmpeg(&program, &e))?;
    let text = String::from_utf8_lossy(&out.stdout);
    Ok(text
        .lines()
        .next()
        .unwrap_or("ffmpeg (unknown version)")
        .to_string())
}

fn missing_ffmpeg(program: &Path, e: &std::io::Error) -> String {
    format!(
        "cannot run `{}` ({e}); video features need the ffmpeg command-line tool: install the Debian package `ffmpeg` (apt-get install ffmpeg) or set VIEWBANK_FFMPEG",
        program.display()
    )
}

/// The raw pixel format ffmpeg writes to the pipe.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum VideoPixels {
    /// `rgb24`: 3 bytes a pixel, R, G, B.
    Rgb24,
    /// `gray12le`: one 16-bit little-endian sample a pixel holding a 12-bit value (0..=4095),
    /// the format of LeRobot's depth videos.
    Gray12le,
}

impl VideoPixels {
    /// ffmpeg's `-pix_fmt` name.
    pub fn ffmpeg_name(self) -> &'static str {
        match self {
            VideoPixels::Rgb24 => "rgb24",
            VideoPixels::Gray12le => "gray12le",
        }
    }

    /// Bytes a pixel.
    pub fn bytes_per_pixel(self) -> usize {
        match self {
            VideoPixels::Rgb24 => 3,
            VideoPixels::Gray12le => 2,
        }
    }
}

/// What the stderr thread reports per frame: its time (seconds) and, when logged, its size
/// (W, H); or ffmpeg's own error messages.
type LogEvent = Result<(f64, Option<(u32, u32)>), String>;

/// One decoded frame: its presentation time in seconds and its raw pixels.
pub struct VideoFrame {
    /// Presentation time, seconds (the file's own clock).
    pub time_s: f64,
    /// Row-major pixels in the decoder's [`VideoPixels`] format.
    pub bytes: Vec<u8>,
}

/// A running `ffmpeg` that decodes one video file forward from a start time.
pub struct VideoDecoder {
    path: PathBuf,
    width: u32,
    height: u32,
    pixels: VideoPixels,
    child: Child,
    stdout: ChildStdout,
    /// Frame times and sizes from the stderr thread, in order; `Err` carries ffmpeg's own
    /// messages.
    times: Receiver<LogEvent>,
    /// The last frame read and not yet handed out (it lies after a requested time).
    pending: Option<VideoFrame>,
    /// The time of the last frame read, seconds.
    last_time_s: Option<f64>,
    /// The last frame [`VideoDecoder::frame_at`] handed out, kept so that a time asked for
    /// twice in a row (two rows with one timestamp, two frames of one row) is served again
    /// instead of being looked for past it.
    last_served: Option<VideoFrame>,
}

impl VideoDecoder {
    /// Starts decoding `path` (frames of `width`×`height`, written as `pixels`) at `start_s`
    /// seconds (0 = the beginning; otherwise ffmpeg seeks once to the keyframe before it and
    /// drops the frames before `start_s`).
    pub fn open(
        path: &Path,
        width: u32,
        height: u32,
        start_s: f64,
        pixels: VideoPixels,
    ) -> Result<Self, String> {
        let program = ffmpeg_program();
        let mut cmd = Command::new(&program);
        cmd.args(["-nostdin", "-hide_banner", "-loglevel", "info"]);
        if start_s > 0.0 {
            cmd.args(["-ss", &format!("{start_s:.6}")]);
        }
        cmd.arg("-copyts")
            .arg("-i")
            .arg(path)
            .args([
                "-map",
                "0:v:0",
                "-vf",
                "showinfo",
                "-fps_mode",
                "passthrough",
            ])
            .args(["-f", "rawvideo", "-pix_fmt", pixels.ffmpeg_name(), "pipe:1"])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        let mut child = cmd.spawn().map_err(|e| missing_ffmpeg(&program, &e))?;
        let stdout = child.stdout.take().ok_or("ffmpeg has no stdout")?;
        let stderr = child.stderr.take().ok_or("ffmpeg has no stderr")?;
        let (tx, times) = channel();
        std::thread::spawn(move || read_showinfo(stderr, &tx));
        Ok(VideoDecoder {
            path: path.to_path_buf(),
            width,
            height,
            pixels,
            child,
            stdout,
            times,
            pending: None,
            last_time_s: None,
            last_served: None,
        })
    }

    /// The file being decoded.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The time of the last frame read, seconds (`None` before the first).
    pub fn last_time_s(&self) -> Option<f64> {
        self.last_time_s
    }

    /// The next frame, or `None` at the end of the video.
    pub fn next_frame(&mut self) -> Result<Option<VideoFrame>, String> {
        if let Some(f) = self.pending.take() {
            return Ok(Some(f));
        }
        let bytes = self.width as usize * self.height as usize * self.pixels.bytes_per_pixel();
        let mut data = vec![0u8; bytes];
        let mut got = 0;
        while got < bytes {
            match self.stdout.read(&mut data[got..]) {
                Ok(0) => break,
                Ok(n) => got += n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(format!("reading ffmpeg's output failed ({e})")),
            }
        }
        if got == 0 {
            return match self.times.recv() {
                Err(_) => self.finish_status().map(|()| None),
                Ok(Err(msg)) => Err(msg),
                Ok(Ok(_)) => Err("ffmpeg logged a frame it did not write".into()),
            };
        }
        if got < bytes {
            return Err(format!(
                "ffmpeg wrote {got} bytes of a frame, not {bytes} ({}x{} {}): is the video {}x{}?",
                self.width,
                self.height,
                self.pixels.ffmpeg_name(),
                self.width,
                self.height
            ));
        }
        let time_s = match self.times.recv() {
            Ok(Ok((_, Some(size)))) if size != (self.width, self.height) => {
                return Err(format!(
                    "the video's frames are {}x{}, not the {}x{} its dataset declares",
                    size.0, size.1, self.width, self.height
                ));
            }
            Ok(Ok((t, _))) => t,
            Ok(Err(msg)) => return Err(msg),
            Err(_) => return Err("ffmpeg's log ended before its frames".into()),
        };
        self.last_time_s = Some(time_s);
        Ok(Some(VideoFrame {
            time_s,
            bytes: data,
        }))
    }

    /// The frame whose time is within `tolerance_s` of `time_s`, reading forward to it.
    /// Times must be asked for in non-decreasing order (the last frame served is served again
    /// for its own time). Errors when the video has no such frame (it ends first, or its next
    /// frame is already later).
    pub fn frame_at(&mut self, time_s: f64, tolerance_s: f64) -> Result<Vec<u8>, String> {
        if let Some(last) = &self.last_served
            && (last.time_s - time_s).abs() <= tolerance_s
        {
            return Ok(last.bytes.clone());
        }
        loop {
            let Some(frame) = self.next_frame()? else {
                return Err(format!(
                    "no frame at {time_s:.6} s (±{tolerance_s} s): the video ends{}",
                    self.last_time_s
                        .map(|t| format!(" at {t:.6} s"))
                        .unwrap_or_else(|| " before its first frame".into())
                ));
            };
            if (frame.time_s - time_s).abs() <= tolerance_s {
                let bytes = frame.bytes.clone();
                self.last_served = Some(frame);
                return Ok(bytes);
            }
            if frame.time_s > time_s {
                let next = frame.time_s;
                self.pending = Some(frame);
                return Err(format!(
                    "no frame at {time_s:.6} s (±{tolerance_s} s): the nearest later frame is at {next:.6} s"
                ));
            }
        }
    }

    fn finish_status(&mut self) -> Result<(), String> {
        let status = self
            .child
            .wait()
            .map_err(|e| format!("waiting for ffmpeg failed ({e})"))?;
        if status.success() {
            Ok(())
        } else {
            Err(format!("ffmpeg failed ({status})"))
        }
    }
}

impl Drop for VideoDecoder {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Reads ffmpeg's stderr: sends each `showinfo` frame's time, and at the end (when ffmpeg
/// reported errors and no frame) its last error lines.
fn read_showinfo(stderr: impl Read, tx: &std::sync::mpsc::Sender<LogEvent>) {
    let mut time_base: Option<(i64, i64)> = None;
    let mut errors: Vec<String> = Vec::new();
    for line in BufReader::new(stderr).lines() {
        let Ok(line) = line else { break };
        if let Some(rest) = line
            .split_once("Parsed_showinfo")
            .and_then(|(_, r)| r.split_once("] ").map(|(_, r)| r))
        {
            if let Some(tb) = rest.strip_prefix("config in time_base: ") {
                time_base = parse_rational(tb.split(',').next().unwrap_or(""));
            } else if let Some(pts) = field_after(rest, "pts:") {
                let size = field_after(rest, "s:").and_then(|s| {
                    let (w, h) = s.split_once('x')?;
                    Some((w.parse().ok()?, h.parse().ok()?))
                });
                let msg = match (pts.parse::<i64>(), time_base) {
                    (Ok(p), Some((num, den))) if den != 0 => {
                        Ok((p as f64 * num as f64 / den as f64, size))
                    }
                    _ => Err(format!(
                        "cannot read a frame time from ffmpeg's log: {rest}"
                    )),
                };
                if tx.send(msg).is_err() {
                    return;
                }
            }
        } else if is_error_line(&line) {
            errors.push(line.trim().to_string());
        }
    }
    if !errors.is_empty() {
        let tail = errors[errors.len().saturating_sub(2)..].join("; ");
        let _ = tx.send(Err(format!("ffmpeg: {tail}")));
    }
}

fn is_error_line(line: &str) -> bool {
    let l = line.to_ascii_lowercase();
    l.contains("error")
        || l.contains("invalid")
        || l.contains("no such file")
        || l.contains("could not")
        || l.contains("failed")
}

fn parse_rational(s: &str) -> Option<(i64, i64)> {
    let (a, b) = s.trim().split_once('/')?;
    Some((a.trim().parse().ok()?, b.trim().parse().ok()?))
}

/// The whitespace-delimited value after `key` (e.g. `pts:   5120` → `5120`).
fn field_after<'a>(text: &'a str, key: &str) -> Option<&'a str> {
    let at = text
        .find(&format!(" {key}"))
        .map(|i| i + 1)
        .or_else(|| text.starts_with(key).then_some(0))?;
    text[at + key.len()..].split_whitespace().next()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn showinfo_fields_parse() {
        let line = "n:   3 pts:   5120 pts_time:0.5     pos:     3154 fmt:yuv420p";
        assert_eq!(field_after(line, "pts:"), Some("5120"));
        assert_eq!(field_after("pts:7 x", "pts:"), Some("7"));
        assert_eq!(field_after("n: 1 pts_time:0.5", "pts:"), None);
        assert_eq!(parse_rational("1/10240"), Some((1, 10240)));
        assert_eq!(parse_rational("x"), None);
    }

    #[test]
    fn times_come_from_the_log() {
        let log = "[Parsed_showinfo_0 @ 0x1] config in time_base: 1/10240, frame_rate: 10/1\n\
                   [Parsed_showinfo_0 @ 0x1] n:   0 pts:   5120 pts_time:0.5 pos: 1 fmt:yuv420p sar:1/1 s:96x72 i:P\n\
                   [Parsed_showinfo_0 @ 0x1] n:   1 pts:   6144 pts_time:0.6 pos: 2\n";
        let (tx, rx) = channel();
        read_showinfo(log.as_bytes(), &tx);
        drop(tx);
        let times: Vec<_> = rx.iter().collect();
        assert_eq!(times, vec![Ok((0.5, Some((96, 72)))), Ok((0.6, None))]);
    }

    #[test]
    fn errors_are_reported_once_at_the_end() {
        let log = "[mov,mp4 @ 0x1] moov atom not found\nx.mp4: Invalid data found when processing input\n";
        let (tx, rx) = channel();
        read_showinfo(log.as_bytes(), &tx);
        drop(tx);
        let msgs: Vec<_> = rx.iter().collect();
        assert_eq!(msgs.len(), 1);
        assert!(
            msgs[0].as_ref().unwrap_err().contains("Invalid data"),
            "{msgs:?}"
        );
    }
}
