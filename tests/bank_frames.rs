//! `bank::read_frames`, the one way out of a bank: every written frame in order, each tensor
//! equal to the shard's bytes, the source metadata attached, and corruption refused (the
//! shard's digest is checked before any frame of it is yielded).

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use viewbank::bank::{BankFrames, read_frames};

fn bank_of_fixtures(dir: &std::path::Path, extra: &[&str]) -> std::path::PathBuf {
    let bank = dir.join("bank");
    generate_ok(&fixtures(), &bank, extra);
    bank
}

#[test]
fn frames_come_in_order_with_every_tensor_of_their_shard() {
    let dir = tempfile::tempdir().unwrap();
    let bank = bank_of_fixtures(dir.path(), &["--frames-per-shard", "4", "--views", "3"]);
    let frames: Vec<_> = read_frames(&bank)
        .unwrap()
        .collect::<Result<_, _>>()
        .unwrap();
    assert_eq!(frames.len(), FIXTURE_FRAMES);
    let (mut shard, mut at) = (Shard::of(&bank, 0), 0usize);
    for (n, f) in frames.iter().enumerate() {
        if at == shard.frame_ids().len() {
            shard = Shard::of(&bank, f.shard);
            at = 0;
        }
        assert_eq!(f.shard, n / 4);
        assert_eq!(f.id, shard.frame_ids()[at]);
        assert_eq!(f.record.frame_index, n);
        assert_eq!(f.record.views.len(), 3);
        assert_eq!(f.record.views.concat(), shard.frame_raw("views", at));
        assert_eq!(f.record.masks.concat(), shard.frame_raw("masks", at));
        assert_eq!(f.record.source_image, shard.frame_raw("source_image", at));
        assert_eq!(f.record.source_image.len(), FIXTURE_W * FIXTURE_H * 3);
        for k in 0..3 {
            let composed = f.record.cam_k_from_cam[k] * f.record.cam_from_robot;
            assert!((composed - f.record.cam_k_from_robot[k]).norm() < 1e-9);
        }
        let k = f.record.intrinsics.matrix();
        let stored = viewbank::bank::shard::read_f64s(shard.frame_raw("intrinsics", at));
        for (i, v) in stored.iter().enumerate() {
            assert_eq!(k[(i / 3, i % 3)], *v);
        }
        assert!(f.record.actions.is_some() == shard.header.tensors.contains_key("actions"));
        at += 1;
    }
}

#[test]
fn skip_to_reads_only_the_shard_of_the_frame() {
    let dir = tempfile::tempdir().unwrap();
    let bank = bank_of_fixtures(dir.path(), &["--frames-per-shard", "2", "--views", "2"]);
    let all: Vec<_> = read_frames(&bank).unwrap().map(Result::unwrap).collect();
    // Shard 0 unreadable: frames of later shards still come, frames of shard 0 do not.
    std::fs::write(bank.join("shard-00000.safetensors"), b"garbage").unwrap();
    let mut it = BankFrames::open(&bank).unwrap();
    it.skip_to(3);
    assert_eq!(it.next().unwrap().unwrap(), all[3]);
    assert_eq!(it.next().unwrap().unwrap(), all[4]);
    let mut it = BankFrames::open(&bank).unwrap();
    it.skip_to(FIXTURE_FRAMES);
    assert!(it.next().is_none());
    let mut it = BankFrames::open(&bank).unwrap();
    assert!(it.next().unwrap().is_err());
    assert!(it.next().is_none(), "the iteration ends after an error");
}

#[test]
fn a_shard_changed_after_it_was_written_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let bank = bank_of_fixtures(dir.path(), &["--views", "2"]);
    let path = bank.join("shard-00000.safetensors");
    let mut bytes = std::fs::read(&path).unwrap();
    let n = bytes.len();
    for b in &mut bytes[n - 3000..n - 2000] {
        *b ^= 0x5a;
    }
    std::fs::write(&path, &bytes).unwrap();
    let err = read_frames(&bank)
        .unwrap()
        .find_map(Result::err)
        .expect("a corrupt shard is an error");
    let msg = err.to_string();
    assert!(
        msg.contains("digest") && msg.contains("shard-00000"),
        "{msg}"
    );
}
