//! A many-file RLDS dataset for scripts/bench/rlds_scale.sh: FILES TFRecord shards of
//! EPISODES episodes each, every episode one of the committed fixture's two
//! (fixtures/rlds/tabletop_sim, 5 and 6 steps of two 96×72 JPEG cameras) under a name of its
//! own, padded with PAD_KB kB of bytes in a feature `features.json` does not name (readers
//! ignore it) so that records weigh what DROID's do (images are nearly all of a record).
//!
//! usage: make_rlds_dataset OUT FILES EPISODES PAD_KB
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::PathBuf;
use viewbank::input::rlds::{example, tfrecord};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    assert!(
        args.len() == 5,
        "usage: make_rlds_dataset OUT FILES EPISODES PAD_KB"
    );
    let out = PathBuf::from(&args[1]);
    let (files, episodes, pad_kb): (usize, usize, usize) = (
        args[2].parse().unwrap(),
        args[3].parse().unwrap(),
        args[4].parse().unwrap(),
    );
    let fixture =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/rlds/tabletop_sim/1.0.0");
    std::fs::create_dir_all(&out).unwrap();
    std::fs::copy(fixture.join("features.json"), out.join("features.json")).unwrap();
    let src = std::fs::read(fixture.join("tabletop_sim-train.tfrecord-00000-of-00001")).unwrap();
    let mut cur = std::io::Cursor::new(&src[..]);
    let at = tfrecord::scan(&mut cur, src.len() as u64).unwrap();
    let records: Vec<_> = at
        .iter()
        .map(|&a| {
            example::decode(&tfrecord::read_record(&mut cur, a, src.len() as u64).unwrap()).unwrap()
        })
        .collect();
    let pad = vec![0x5au8; pad_kb * 1000];
    let mut total = 0u64;
    for f in 0..files {
        let mut bytes = Vec::new();
        for e in 0..episodes {
            let mut features = records[e % records.len()].clone();
            features.insert(
                "episode_metadata/file_path".into(),
                example::Feature::from_bytes(vec![format!("/data/f{f:05}/ep{e}.h5").into_bytes()]),
            );
            features.insert(
                "padding/bytes".into(),
                example::Feature::from_bytes(vec![pad.clone()]),
            );
            bytes.extend(tfrecord::frame(&example::encode(features)));
        }
        total += bytes.len() as u64;
        let name = format!("tabletop_sim-train.tfrecord-{f:05}-of-{files:05}");
        std::fs::write(out.join(name), bytes).unwrap();
    }
    let info = serde_json::json!({
        "fileFormat": "tfrecord", "moduleName": "make_rlds_dataset", "name": "tabletop_sim",
        "version": "1.0.0",
        "splits": [{"name": "train", "numBytes": total.to_string(),
            "filepathTemplate": "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}",
            "shardLengths": vec![episodes.to_string(); files]}],
    });
    std::fs::write(out.join("dataset_info.json"), info.to_string()).unwrap();
    println!(
        "{}",
        serde_json::json!({"files": files, "episodes": files * episodes, "bytes": total})
    );
}
