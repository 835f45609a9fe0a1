//! Issue #12, item 2: a shard is kept on resume only if the inputs it was made from are
//! unchanged (`inputs_blake3` in its metadata); otherwise it is rebuilt and reported, and
//! `--overwrite` rebuilds every shard.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use serde_json::Value;
use std::path::Path;

fn rebuilt(summary: &Value) -> Vec<(String, String)> {
    summary["shards_rebuilt"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| {
            (
                r["file"].as_str().unwrap().to_string(),
                r["reason"].as_str().unwrap().to_string(),
            )
        })
        .collect()
}

/// Rewrites a PNG with its pixels inverted (same size, same path).
fn invert_png(path: &Path) {
    let mut img = image::open(path).unwrap();
    img.invert();
    img.save(path).unwrap();
}

#[test]
fn issue12_a_changed_image_rebuilds_its_shard_and_says_so() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = copy_fixtures(tmp.path());
    let bank = tmp.path().join("bank");
    let args = ["--frames-per-shard", "2", "--json", "--quiet"];
    let first = generate_ok(&ds, &bank, &args).json();
    assert_eq!(first["shards_written"], 3);
    let before = Shard::of(&bank, 1).frame_raw("source_image", 0).to_vec();

    // Unchanged inputs: everything kept, nothing rebuilt.
    let again = generate_ok(&ds, &bank, &args).json();
    assert_eq!(
        (
            again["shards_kept"].as_u64(),
            again["shards_written"].as_u64()
        ),
        (Some(3), Some(0))
    );
    assert!(rebuilt(&again).is_empty());

    // Frame 2 (shard 1) gets new pixels under the same path.
    let frame2 = &read_manifest(&ds)[2];
    invert_png(&ds.join(frame2["image"].as_str().unwrap()));
    let run = generate(&ds, &bank, &["--frames-per-shard", "2", "--json"]);
    run.expect_code(0);
    let summary = run.json();
    assert_eq!(
        rebuilt(&summary),
        vec![(
            "shard-00001.safetensors".to_string(),
            "inputs changed".to_string()
        )]
    );
    assert_eq!(
        (
            summary["shards_kept"].as_u64(),
            summary["shards_written"].as_u64()
        ),
        (Some(2), Some(1))
    );
    assert!(
        run.stderr
            .contains("shard-00001.safetensors rebuilt: inputs changed"),
        "{}",
        run.stderr
    );
    let after = Shard::of(&bank, 1).frame_raw("source_image", 0).to_vec();
    assert_ne!(before, after, "the rebuilt shard holds the new image");
    let expected: Vec<u8> = before.iter().map(|b| 255 - b).collect();
    assert_eq!(after, expected);
    assert_verifies(&bank);

    // A changed depth file too.
    let depth5 = ds.join(read_manifest(&ds)[5]["depth"].as_str().unwrap());
    let mut d = read_depth_png(&depth5);
    d.pixels_mut()
        .for_each(|p| p.0[0] = p.0[0].saturating_add(7));
    d.save(&depth5).unwrap();
    let summary = generate_ok(&ds, &bank, &args).json();
    assert_eq!(
        rebuilt(&summary),
        vec![(
            "shard-00002.safetensors".to_string(),
            "inputs changed".to_string()
        )]
    );
    assert_verifies(&bank);
}

#[test]
fn issue12_overwrite_rebuilds_every_shard_even_of_the_same_config() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    let args = ["--frames-per-shard", "2", "--json", "--quiet"];
    generate_ok(&fixtures(), &bank, &args);
    let before = bank_bytes(&bank);
    let mut with_overwrite = args.to_vec();
    with_overwrite.push("--overwrite");
    let summary = generate_ok(&fixtures(), &bank, &with_overwrite).json();
    assert_eq!(
        (
            summary["shards_kept"].as_u64(),
            summary["shards_written"].as_u64()
        ),
        (Some(0), Some(3))
    );
    // Same inputs, same bytes.
    assert_eq!(before, bank_bytes(&bank));
}

#[test]
fn issue12_a_shard_without_recorded_inputs_is_rebuilt() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    let args = ["--frames-per-shard", "2", "--json", "--quiet"];
    generate_ok(&fixtures(), &bank, &args);
    // Rename the metadata key in place (same length, so the header stays valid): the shard
    // now looks like one written before input digests were recorded.
    let path = bank.join("shard-00000.safetensors");
    let mut bytes = std::fs::read(&path).unwrap();
    let at = bytes
        .windows(13)
        .position(|w| w == b"inputs_blake3")
        .unwrap();
    bytes[at..at + 13].copy_from_slice(b"inputs_blakeX");
    std::fs::write(&path, &bytes).unwrap();
    let summary = generate_ok(&fixtures(), &bank, &args).json();
    let r = rebuilt(&summary);
    assert_eq!(r.len(), 1, "{r:?}");
    assert_eq!(r[0].0, "shard-00000.safetensors");
    assert!(r[0].1.starts_with("inputs not recorded"), "{r:?}");
    assert_verifies(&bank);
}

#[test]
fn issue12_a_changed_lerobot_video_rebuilds_its_shards() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = tmp.path().join("v30");
    copy_dir(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/lerobot/v30"),
        &ds,
    );
    let cameras = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/lerobot/cameras.json");
    let bank = tmp.path().join("bank");
    let cam = cameras.to_str().unwrap();
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/models/plane.onnx");
    let args = [
        "--views",
        "2",
        "--min-coverage",
        "0.05",
        "--model",
        model.to_str().unwrap(),
        "--calibration",
        cam,
        "--camera",
        "observation.images.front",
        "--frames-per-shard",
        "8",
        "--json",
        "--quiet",
    ];
    let first = generate_ok(&ds, &bank, &args).json();
    let shards = first["shards_written"].as_u64().unwrap();
    assert!(shards >= 2);
    // Trailing bytes after the last box: same frames for the decoder, different file.
    let videos: Vec<_> = walk(&ds.join("videos"));
    assert!(!videos.is_empty());
    for v in &videos {
        let mut f = std::fs::OpenOptions::new().append(true).open(v).unwrap();
        std::io::Write::write_all(&mut f, &[0u8; 8]).unwrap();
    }
    let summary = generate_ok(&ds, &bank, &args).json();
    assert_eq!(rebuilt(&summary).len() as u64, shards, "{summary}");
    assert!(
        rebuilt(&summary)
            .iter()
            .all(|(_, why)| why == "inputs changed")
    );
}

fn walk(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else if p.extension().is_some_and(|x| x == "mp4") {
            out.push(p);
        }
    }
    out
}
