//! The I/O floor of a `generate` run, for scripts/bench/run.sh: decode every frame's image and
//! depth (in parallel on all cores, like `generate`), then write the same number of output
//! bytes in the same number of files (temporary name, sync, rename) — and nothing else.
//!
//! usage: io_floor DATASET OUT_DIR TOTAL_BYTES FILES
#![allow(clippy::unwrap_used, clippy::expect_used)]

use rayon::prelude::*;
use std::io::Write;
use std::time::Instant;
use viewbank::input::{Dataset, dir::LoadOptions};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    assert!(
        args.len() == 5,
        "usage: io_floor DATASET OUT_DIR TOTAL_BYTES FILES"
    );
    let dataset = Dataset::load(args[1].as_ref(), LoadOptions::default()).unwrap();
    let out = std::path::PathBuf::from(&args[2]);
    let total: u64 = args[3].parse().unwrap();
    let files: u64 = args[4].parse().unwrap();
    std::fs::create_dir_all(&out).unwrap();
    let t0 = Instant::now();
    let decoded: usize = dataset
        .frames
        .par_iter()
        .map(|f| {
            let img = viewbank::imageio::read_rgb(&f.image).unwrap();
            let depth = f.depth.as_ref().map(|d| {
                viewbank::imageio::read_depth(d, f.depth_scale, f.width, f.height).unwrap()
            });
            img.data.len() + depth.map_or(0, |d| d.depth_m.len())
        })
        .sum();
    let t_decode = t0.elapsed().as_secs_f64();
    let chunk = vec![0x5au8; 1 << 20];
    for i in 0..files {
        let n = total / files + u64::from(i < total % files);
        let tmp = out.join(format!(".floor-{i:05}.tmp"));
        let mut f = std::io::BufWriter::new(std::fs::File::create(&tmp).unwrap());
        let mut left = n;
        while left > 0 {
            let k = left.min(chunk.len() as u64) as usize;
            f.write_all(&chunk[..k]).unwrap();
            left -= k as u64;
        }
        let f = f.into_inner().unwrap();
        f.sync_all().unwrap();
        std::fs::rename(&tmp, out.join(format!("floor-{i:05}.bin"))).unwrap();
    }
    let t_all = t0.elapsed().as_secs_f64();
    println!(
        "{{\"frames\": {}, \"decoded_values\": {decoded}, \"decode_s\": {t_decode:.4}, \"write_s\": {:.4}, \"total_s\": {t_all:.4}, \"bytes\": {total}}}",
        dataset.frames.len(),
        t_all - t_decode
    );
}
