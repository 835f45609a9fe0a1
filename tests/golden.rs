//! Golden files for the bank format, made from `fixtures/tabletop` with default flags:
//! - `tests/golden/index.json`: the whole `index.json` (`tool_version` written as `<version>`),
//!   so any change to the config, the totals, the coverage summary or a shard's bytes (its
//!   sha256) shows up here;
//! - `tests/golden/shard-00000.header.json`: the JSON header of shard-00000 (tensor names,
//!   dtypes, shapes, data offsets and `__metadata__`), byte for byte without its space padding;
//! - `tests/golden/inspect.txt`: the text of `viewbank inspect` (version written as `<version>`).
//!
//! After an intended format or output change, regenerate them and review the diff:
//!
//!     VIEWBANK_BLESS=1 cargo test --test golden
//!
//! The shard bytes come from f32/f64 arithmetic and libm (sin, cos, cbrt), so they are pinned
//! for the platform the goldens were blessed on (x86_64 Linux).

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use std::ffi::OsStr;
use std::path::{Path, PathBuf};

fn golden_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden")
}

fn blessing() -> bool {
    std::env::var_os("VIEWBANK_BLESS").is_some_and(|v| v == "1")
}

/// Compares `actual` with the golden file `name` (or rewrites it when blessing).
fn check_golden(name: &str, actual: &str) {
    let path = golden_dir().join(name);
    if blessing() {
        std::fs::create_dir_all(golden_dir()).unwrap();
        std::fs::write(&path, actual).unwrap();
        return;
    }
    let expected = std::fs::read_to_string(&path).unwrap_or_else(|e| {
        panic!(
            "cannot read {} ({e}); run `VIEWBANK_BLESS=1 cargo test --test golden`",
            path.display()
        )
    });
    if expected != actual {
        let at = expected
            .bytes()
            .zip(actual.bytes())
            .position(|(a, b)| a != b)
            .unwrap_or(expected.len().min(actual.len()));
        let from = at.saturating_sub(120);
        let window = |s: &str| {
            let end = (at + 120).min(s.len());
            s.get(from..end)
                .unwrap_or("<non-UTF-8 boundary>")
                .to_owned()
        };
        panic!(
            "{} differs from the output at byte {at}:\n--- golden\n…{}…\n--- actual\n…{}…\n\
             If the change is intended, run `VIEWBANK_BLESS=1 cargo test --test golden` and review \
             the diff.",
            path.display(),
            window(&expected),
            window(actual)
        );
    }
}

/// A bank of the fixtures with default flags.
fn default_bank(dir: &Path) -> PathBuf {
    let bank = dir.join("bank");
    generate_ok(&fixtures(), &bank, &["--quiet", "--render", "points"]);
    bank
}

#[test]
fn golden_index_json() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = default_bank(tmp.path());
    let text = std::fs::read_to_string(bank.join("index.json")).unwrap();
    let version_line = format!("\"tool_version\": \"{}\"", env!("CARGO_PKG_VERSION"));
    assert_eq!(text.matches(&version_line).count(), 1, "{text}");
    check_golden(
        "index.json",
        &text.replace(&version_line, "\"tool_version\": \"<version>\""),
    );
}

#[test]
fn golden_shard_header() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = default_bank(tmp.path());
    let bytes = std::fs::read(bank.join("shard-00000.safetensors")).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header = std::str::from_utf8(&bytes[8..8 + n]).unwrap();
    // safetensors layout: the header is padded with spaces to a multiple of 8 bytes.
    assert_eq!(n % 8, 0, "header length {n}");
    let json = header.trim_end_matches(' ');
    assert!(n - json.len() < 8, "more padding than needed");
    assert!(json.starts_with("{\"__metadata__\":"), "{json}");
    // Whatever is blessed, the tensors must be issue 2's, with f = 6 frames, K = 10 views,
    // H×W = 72×96, actions T×D = 8×8, state S = 8, and issue 14's action_valid [f, T].
    let v: serde_json::Value = serde_json::from_str(json).unwrap();
    let expected: [(&str, &str, &[usize]); 12] = [
        ("source_image", "U8", &[6, 72, 96, 3]),
        ("views", "U8", &[6, 10, 72, 96, 3]),
        ("masks", "BOOL", &[6, 10, 72, 96]),
        ("coverage", "F32", &[6, 10]),
        ("cam_k_from_cam", "F64", &[6, 10, 4, 4]),
        ("cam_k_from_robot", "F64", &[6, 10, 4, 4]),
        ("cam_from_robot", "F64", &[6, 4, 4]),
        ("intrinsics", "F64", &[6, 3, 3]),
        ("frame_index", "I64", &[6]),
        ("actions", "F32", &[6, 8, 8]),
        ("state", "F32", &[6, 8]),
        ("action_valid", "BOOL", &[6, 8]),
    ];
    let obj = v.as_object().unwrap();
    assert_eq!(obj.len(), expected.len() + 1, "tensors: {:?}", obj.keys());
    for (name, dtype, shape) in expected {
        assert_eq!(v[name]["dtype"], dtype, "{name}");
        assert_eq!(v[name]["shape"], serde_json::json!(shape), "{name}");
    }
    let meta = &v["__metadata__"];
    assert_eq!(meta["format"], "viewbank/1");
    for key in ["frame_ids", "episodes", "instructions", "config"] {
        let value: serde_json::Value = serde_json::from_str(meta[key].as_str().unwrap()).unwrap();
        assert!(value.is_array() || value.is_object(), "{key}: {value}");
    }
    check_golden("shard-00000.header.json", &format!("{json}\n"));
}

#[test]
fn golden_inspect_text() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = default_bank(tmp.path());
    let run = viewbank([OsStr::new("inspect"), bank.as_os_str()]);
    run.expect_code(0);
    let version = format!("viewbank {})", env!("CARGO_PKG_VERSION"));
    assert!(run.stdout.contains(&version), "{}", run.stdout);
    check_golden(
        "inspect.txt",
        &run.stdout
            .replace(&version, "viewbank <version>)")
            .replace(bank.to_str().unwrap(), "BANK"),
    );
}

/// `generate` streams a shard's views to disk as frames arrive (header written first); encoding
/// the same tensors in one go with `write_shard` must give the same bytes, for a shard whose
/// images come first (96×72) and one whose images come last (W·H = 7500, not a multiple of 8).
#[test]
fn a_streamed_shard_equals_the_same_tensors_written_at_once() {
    use std::borrow::Cow;
    use viewbank::bank::{TensorData, write_shard};
    use viewbank::schema::{ShardDims, shard_tensors, views_first};
    let tmp = tempfile::tempdir().unwrap();
    for (resize, images_first) in [(None, true), (Some("100x75"), false)] {
        let bank = tmp.path().join(format!("bank-{images_first}"));
        let mut args = vec!["--quiet"];
        if let Some(r) = resize {
            args.extend(["--resize", r]);
        }
        generate_ok(&fixtures(), &bank, &args);
        let shard = Shard::of(&bank, 0);
        let views = shard.shape("views");
        let dims = ShardDims {
            frames: views[0],
            views: views[1],
            height: views[2],
            width: views[3],
            actions: Some((8, 8)),
            state: Some(8),
            action_valid: true,
            lerobot: false,
        };
        assert_eq!(views_first(&dims), images_first);
        assert_eq!(shard.header.order[0] == "views", images_first);
        let tensors: Vec<TensorData<'_>> = shard_tensors(&dims)
            .into_iter()
            .map(|spec| TensorData {
                chunks: vec![Cow::Borrowed(shard.raw(spec.name))],
                spec,
            })
            .collect();
        let again = tmp.path().join(format!("again-{images_first}"));
        std::fs::create_dir_all(&again).unwrap();
        write_shard(&again, "s.safetensors", &shard.header.metadata, tensors).unwrap();
        assert!(
            std::fs::read(again.join("s.safetensors")).unwrap() == shard.bytes,
            "{resize:?}: the streamed shard differs from write_shard's"
        );
    }
}

/// Issue #22: mesh banks (the default renderer) have goldens of their own: `index.json`
/// (config with `render`, totals, coverage, every shard's BLAKE3) and the `inspect` text.
#[test]
fn golden_mesh_bank() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("mesh");
    generate_ok(&fixtures(), &bank, &["--quiet"]);
    let text = std::fs::read_to_string(bank.join("index.json")).unwrap();
    assert!(text.contains("\"kind\": \"mesh\""), "{text}");
    let version_line = format!("\"tool_version\": \"{}\"", env!("CARGO_PKG_VERSION"));
    check_golden(
        "mesh-index.json",
        &text.replace(&version_line, "\"tool_version\": \"<version>\""),
    );
    let run = viewbank([OsStr::new("inspect"), bank.as_os_str()]);
    run.expect_code(0);
    assert!(run.stdout.contains("render        mesh"), "{}", run.stdout);
    let version = format!("viewbank {})", env!("CARGO_PKG_VERSION"));
    let shown = run
        .stdout
        .replace(&version, "viewbank <version>)")
        .replace(bank.to_str().unwrap(), "BANK");
    check_golden("mesh-inspect.txt", &shown);
}
