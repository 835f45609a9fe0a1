use super::*;
use crate::testutil::{make_bank, patch_header};

fn bank_dir() -> tempfile::TempDir {
    let d = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    make_bank(d.path());
    d
}

fn shard(d: &tempfile::TempDir) -> PathBuf {
    d.path().join(schema::shard_file_name(0))
}

#[test]
fn opens_the_fixture_bank() -> Result<()> {
    let d = bank_dir();
    let b = Bank::open(d.path())?;
    assert_eq!(
        (b.len(), b.views(), b.image_size(), b.horizon, b.state_dim),
        (6, 10, (48, 64), 8, Some(8))
    );
    assert_eq!(b.frame_id(0), "ep0/000");
    assert_eq!(b.episode(3), Some("ep1"));
    assert_eq!(b.instruction(0), Some("pick up the green block"));
    // frames.jsonl, ep0/000: actions[0] and state.
    let a0 = b.actions(0)[0];
    let want = [
        0.519341, 0.123934, 0.310124, 0.979822, -0.19987, 0.0, 0.0, 1.0,
    ];
    assert!(
        a0.iter().zip(want).all(|(x, y)| (x - y).abs() < 1e-6),
        "{a0:?}"
    );
    assert_eq!(b.state(0).map(|s| s[0]), Some(0.548624));
    assert_eq!(b.source_image(0).len(), 48 * 64 * 3);
    assert_eq!(b.view(5, 9).len(), 48 * 64 * 3);
    assert_eq!(b.cam_from_robot(0)[15], 1.0);
    assert_eq!(b.cam_k_from_robot(0, 9)[15], 1.0);
    Ok(())
}

#[test]
fn wrong_format_version_in_index_or_shard() {
    let d = bank_dir();
    let idx = d.path().join(schema::INDEX_FILE);
    let text = std::fs::read_to_string(&idx).unwrap_or_default();
    std::fs::write(&idx, text.replacen("viewbank/1", "viewbank/9", 1))
        .unwrap_or_else(|e| panic!("{e}"));
    let e = Bank::open(d.path()).err();
    assert!(
        matches!(&e, Some(TrainError::FormatVersion { found, .. }) if found == "viewbank/9"),
        "{e:?}"
    );
    std::fs::write(&idx, text).unwrap_or_else(|e| panic!("{e}"));
    patch_header(
        &shard(&d),
        "\"format\":\"viewbank/1\"",
        "\"format\":\"viewbank/2\"",
    );
    let e = Bank::open(d.path()).err();
    assert!(
        matches!(&e, Some(TrainError::FormatVersion { path, .. }) if path.ends_with("shard-00000.safetensors")),
        "{e:?}"
    );
}

#[test]
fn bank_without_actions_is_refused() {
    let d = bank_dir();
    patch_header(&shard(&d), "\"actions\"", "\"actionz\"");
    let e = Bank::open(d.path()).err();
    assert!(matches!(e, Some(TrainError::NoActions { .. })), "{e:?}");
    let msg = e.map(|e| e.to_string()).unwrap_or_default();
    assert!(
        msg.contains("no `actions`") && msg.contains("shard-00000"),
        "{msg}"
    );
}

#[test]
fn missing_tensor_and_wrong_dtype() {
    let d = bank_dir();
    patch_header(&shard(&d), "\"coverage\"", "\"coveragX\"");
    let e = Bank::open(d.path()).err();
    assert!(
        matches!(&e, Some(TrainError::MissingTensor { tensor, .. }) if tensor == "coverage"),
        "{e:?}"
    );
    let d = bank_dir();
    // BOOL → U8 with two spaces of JSON whitespace keeps the header length.
    patch_header(
        &shard(&d),
        "\"masks\":{\"dtype\":\"BOOL\"",
        "\"masks\":{\"dtype\":\"U8\"  ",
    );
    let e = Bank::open(d.path()).err();
    assert!(
        matches!(&e, Some(TrainError::DTypeMismatch { tensor, .. }) if tensor == "masks"),
        "{e:?}"
    );
}

#[test]
fn shapes_that_disagree_with_the_index() {
    let d = bank_dir();
    let idx = d.path().join(schema::INDEX_FILE);
    let text = std::fs::read_to_string(&idx).unwrap_or_default();
    std::fs::write(
        &idx,
        text.replacen(
            "\"views\": 10,\n  \"width\"",
            "\"views\": 9,\n  \"width\"",
            1,
        ),
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let e = Bank::open(d.path()).err();
    match e {
        Some(TrainError::ShapeMismatch {
            tensor,
            expected,
            actual,
            ..
        }) => {
            // The first tensor in file order with a K dimension.
            assert_eq!(tensor, "views");
            assert_eq!(
                (expected, actual),
                (vec![6, 9, 48, 64, 3], vec![6, 10, 48, 64, 3])
            );
        }
        other => panic!("{other:?}"),
    }
    // Actions with D = 7 per position: the header says [6, 8, 8]; claim [6, 8, 7]... would not
    // tile the data, which the shard reader rejects first; its error is typed too.
    let d = bank_dir();
    patch_header(&shard(&d), "\"shape\":[6,8,8]", "\"shape\":[6,8,7]");
    let e = Bank::open(d.path()).err();
    assert!(matches!(e, Some(TrainError::Shard(_))), "{e:?}");
}

#[test]
fn truncated_shard() {
    let d = bank_dir();
    let p = shard(&d);
    let len = std::fs::metadata(&p).map(|m| m.len()).unwrap_or(0);
    let f = std::fs::OpenOptions::new()
        .write(true)
        .open(&p)
        .unwrap_or_else(|e| panic!("{e}"));
    f.set_len(len - 100).unwrap_or_else(|e| panic!("{e}"));
    let e = Bank::open(d.path()).err();
    assert!(
        matches!(e, Some(TrainError::Truncated { expected_bytes, actual_bytes, .. }) if expected_bytes == len && actual_bytes == len - 100),
        "{e:?}"
    );
    let e = Bank::open(&d.path().join("nope")).err();
    assert!(matches!(e, Some(TrainError::Io { .. })), "{e:?}");
}
