//! End-to-end: `viewbank-train train` then `eval` on a bank of the committed fixtures.

mod common;

use std::process::Command;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_viewbank-train"))
}

#[test]
fn train_then_eval_json_and_table() {
    let bank = common::bank();
    let run = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    let out = bin()
        .args(["train", "--bank"])
        .arg(bank.path())
        .arg("--out")
        .arg(run.path())
        .args([
            "--variant",
            "oc-vla++",
            "--generator",
            "flow",
            "--steps",
            "3",
            "--batch",
            "2",
            "--lr",
            "1e-3",
            "--json",
        ])
        .output()
        .unwrap_or_else(|e| panic!("{e}"));
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_default();
    assert_eq!(summary["steps"], 3);
    let log = std::fs::read_to_string(run.path().join("log.jsonl")).unwrap_or_default();
    let first: serde_json::Value =
        serde_json::from_str(log.lines().next().unwrap_or("")).unwrap_or_default();
    for key in [
        "step", "lr", "loss", "gen_c", "gen_s", "eq", "eq_p", "eq_r", "eq_g",
    ] {
        assert!(
            first.get(key).is_some_and(|v| v.is_number()),
            "{key} in {first}"
        );
    }
    let eval = bin()
        .args(["eval", "--bank"])
        .arg(bank.path())
        .arg("--checkpoint")
        .arg(run.path())
        .arg("--json")
        .output()
        .unwrap_or_else(|e| panic!("{e}"));
    assert!(
        eval.status.success(),
        "{}",
        String::from_utf8_lossy(&eval.stderr)
    );
    let r: serde_json::Value = serde_json::from_slice(&eval.stdout).unwrap_or_default();
    assert_eq!(
        (r["frames"].as_u64(), r["split"].as_str()),
        (Some(3), Some("heldout"))
    );
    for group in ["original", "synthesized"] {
        for key in ["translation_cm", "rotation_deg", "gripper"] {
            assert!(
                r[group][key].as_f64().is_some_and(f64::is_finite),
                "{group}.{key}"
            );
        }
    }
    let table = bin()
        .args(["eval", "--bank"])
        .arg(bank.path())
        .arg("--checkpoint")
        .arg(run.path())
        .output();
    let table = table
        .map(|o| String::from_utf8_lossy(&o.stdout).into_owned())
        .unwrap_or_default();
    assert!(
        table.contains("translation_cm") && table.contains("synthesized"),
        "{table}"
    );
    // Rerunning without --resume is a usage error (exit 2).
    let again = bin()
        .args(["train", "--bank"])
        .arg(bank.path())
        .arg("--out")
        .arg(run.path())
        .args(["--steps", "3"])
        .output()
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(
        again.status.code(),
        Some(2),
        "{}",
        String::from_utf8_lossy(&again.stderr)
    );
}

#[test]
fn a_bank_without_actions_is_refused_clearly() {
    let bank = common::bank();
    let shard = bank.path().join("shard-00000.safetensors");
    let mut bytes = std::fs::read(&shard).unwrap_or_default();
    let at = bytes
        .windows(9)
        .position(|w| w == b"\"actions\"")
        .unwrap_or(0);
    bytes[at + 1..at + 8].copy_from_slice(b"actionz");
    std::fs::write(&shard, bytes).unwrap_or_else(|e| panic!("{e}"));
    let run = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    let out = bin()
        .args(["train", "--bank"])
        .arg(bank.path())
        .arg("--out")
        .arg(run.path().join("r"))
        .args(["--steps", "1"])
        .output()
        .unwrap_or_else(|e| panic!("{e}"));
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1));
    assert!(
        err.contains("no `actions` tensor") && err.contains("shard-00000"),
        "{err}"
    );
}
