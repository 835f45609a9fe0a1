//! The binary's [`viewbank::progress::Progress`] handles: an indicatif bar on a terminal, plain
//! lines otherwise, nothing with `--quiet`.

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::io::IsTerminal;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;
use viewbank::progress::{NoProgress, Progress};

/// Picks the reporter for this run.
pub fn reporter(quiet: bool) -> Box<dyn Progress> {
    if quiet {
        Box::new(NoProgress)
    } else if std::io::stderr().is_terminal() {
        Box::new(Bar::new())
    } else {
        Box::new(Lines::default())
    }
}

struct Bar {
    bar: ProgressBar,
    views: AtomicU64,
    geometry: AtomicU64,
    started: Instant,
}

impl Bar {
    fn new() -> Self {
        let bar = ProgressBar::with_draw_target(Some(0), ProgressDrawTarget::stderr());
        bar.set_style(
            ProgressStyle::with_template(
                "{spinner} [{elapsed_precise}] {wide_bar} {pos}/{len} frames  {msg}  ETA {eta}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        Bar {
            bar,
            views: AtomicU64::new(0),
            geometry: AtomicU64::new(0),
            started: Instant::now(),
        }
    }
}

impl Bar {
    fn update(&self) {
        let v = self.views.load(Ordering::Relaxed);
        let rate = v as f64 / self.started.elapsed().as_secs_f64().max(1e-6);
        let g = self.geometry.load(Ordering::Relaxed);
        self.bar.set_message(format!(
            "geometry {g}/{}  {rate:.0} views/s",
            self.bar.length().unwrap_or(0)
        ));
    }
}

impl Progress for Bar {
    fn start(&self, frames: u64) {
        self.bar.set_length(frames);
    }
    fn geometry_done(&self, frames: u64) {
        self.geometry.fetch_add(frames, Ordering::Relaxed);
        self.update();
    }
    fn frame_done(&self, views: u64, _failed: bool) {
        self.views.fetch_add(views, Ordering::Relaxed);
        self.update();
        self.bar.inc(1);
    }
    fn note(&self, msg: &str) {
        self.bar.println(msg);
    }
    fn finish(&self) {
        self.bar.finish_and_clear();
    }
}

#[derive(Default)]
struct Lines {
    total: AtomicU64,
    done: AtomicU64,
    last: Mutex<Option<Instant>>,
}

impl Progress for Lines {
    fn start(&self, frames: u64) {
        self.total.store(frames, Ordering::Relaxed);
        eprintln!("viewbank: {frames} frames to process");
    }
    fn frame_done(&self, _views: u64, _failed: bool) {
        self.done.fetch_add(1, Ordering::Relaxed);
    }
    fn shard_done(&self, file: &str, frames: usize, kept: bool) {
        let mut last = self.last.lock().unwrap_or_else(|p| p.into_inner());
        if kept {
            eprintln!("viewbank: {file} already complete, kept");
        } else {
            eprintln!(
                "viewbank: wrote {file} ({frames} frames; {}/{} frames done)",
                self.done.load(Ordering::Relaxed),
                self.total.load(Ordering::Relaxed)
            );
        }
        *last = Some(Instant::now());
    }
    fn note(&self, msg: &str) {
        eprintln!("viewbank: {msg}");
    }
}
