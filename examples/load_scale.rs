//! Start-up cost of one `generate` task, for scripts/bench/load_scale.sh: loads the frames a
//! `--partition I/N` task holds (viewbank's format or a LeRobot dataset, exactly as
//! `generate` does before any work) and prints one JSON line with the frames in the whole
//! input and in the task, the load time, the process's peak RSS and the bytes it read.
//! An RLDS dataset keeps its step table in `LOAD_SCALE_BANK` (the bank directory `generate`
//! would use; default: a temporary directory, removed at the end, so the steps are counted).
//!
//! usage: load_scale DATASET I/N [CALIBRATION.json CAMERA]
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::Instant;
use viewbank::pipeline::{GenerateOptions, plan::load_window};

/// Peak resident set size of this process, MB (`VmHWM` of /proc/self/status).
fn peak_rss_mb() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .map_or(0.0, |kb| kb / 1024.0)
}

/// Bytes this process has read through read(2) and friends (`rchar` of /proc/self/io; page
/// cache hits included).
fn bytes_read() -> u64 {
    let io = std::fs::read_to_string("/proc/self/io").unwrap_or_default();
    io.lines()
        .find_map(|l| l.strip_prefix("rchar:"))
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or(0)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    assert!(
        args.len() == 3 || args.len() == 5,
        "usage: load_scale DATASET I/N [CALIBRATION.json CAMERA]"
    );
    let given = std::env::var("LOAD_SCALE_BANK").ok();
    let scratch = std::env::temp_dir().join(format!("load-scale-{}", std::process::id()));
    let bank = given.map_or_else(|| scratch.clone(), std::path::PathBuf::from);
    let mut opts = GenerateOptions::new(&args[1], &bank);
    opts.partition = args[2].parse().unwrap();
    if args.len() == 5 {
        opts.lerobot.calibration = Some(args[3].clone().into());
        opts.lerobot.cameras = vec![args[4].clone()];
    }
    let opts = opts.checked().unwrap();
    let read0 = bytes_read();
    let t0 = Instant::now();
    let dataset = load_window(&opts).unwrap();
    let load_s = t0.elapsed().as_secs_f64();
    let read_mb = (bytes_read() - read0) as f64 / 1e6;
    let _ = std::fs::remove_dir_all(&scratch);
    println!(
        "{}",
        serde_json::json!({
            "dataset": args[1],
            "partition": args[2],
            "frames_total": dataset.total_frames,
            "frames_loaded": dataset.frames.len(),
            "load_s": load_s,
            "peak_rss_mb": peak_rss_mb(),
            "read_mb": read_mb,
        })
    );
}
