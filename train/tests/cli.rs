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

/// Issue #16: the sampler and EMA options reach `eval`: an unclipped sampler that starts at
/// t = T − 1 is a one-line usage error, the overrides show in the report, `--raw-weights`
/// evaluates other weights than the EMA, and `--diagnose` reports its figures.
#[test]
fn eval_sampler_options_ema_and_diagnose() {
    let bank = common::bank();
    let run = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    let train = |extra: &[&str]| {
        bin()
            .args(["train", "--bank"])
            .arg(bank.path())
            .arg("--out")
            .arg(run.path())
            .args([
                "--variant",
                "oc-vla++",
                "--steps",
                "4",
                "--batch",
                "2",
                "--lr",
                "1e-3",
            ])
            .args(extra)
            .output()
            .unwrap_or_else(|e| panic!("{e}"))
    };
    let refused = train(&["--clip-sample", "false", "--ddim-spacing", "trailing"]);
    let err = String::from_utf8_lossy(&refused.stderr);
    assert_eq!(refused.status.code(), Some(2), "{err}");
    assert!(
        err.contains("starts at t = 99") && err.trim().lines().count() == 1,
        "{err}"
    );
    let ok = train(&[]);
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    let ckpt = run.path().join("step-00000004");
    for f in ["model.safetensors", "ema.safetensors", "checkpoint.json"] {
        assert!(ckpt.join(f).is_file(), "{f}");
    }
    let eval = |extra: &[&str]| -> (Option<i32>, serde_json::Value, String) {
        let o = bin()
            .args(["eval", "--bank"])
            .arg(bank.path())
            .arg("--checkpoint")
            .arg(run.path())
            .arg("--json")
            .args(extra)
            .output()
            .unwrap_or_else(|e| panic!("{e}"));
        (
            o.status.code(),
            serde_json::from_slice(&o.stdout).unwrap_or_default(),
            String::from_utf8_lossy(&o.stderr).into_owned(),
        )
    };
    let (code, ema, err) = eval(&["--diagnose"]);
    assert_eq!(code, Some(0), "{err}");
    assert_eq!(ema["weights"], "ema");
    assert_eq!(ema["sampling"]["clip_sample"], true);
    assert_eq!(ema["sampling"]["inference_steps"], 10);
    let d = &ema["diagnose"];
    assert_eq!(d["probes"].as_array().map(Vec::len), Some(3), "{d}");
    assert_eq!(d["probes"][2]["time"], "t = 99");
    for key in ["mean_predictor_cm", "sample_spread_cm", "target_spread_cm"] {
        assert!(d[key].as_f64().is_some_and(f64::is_finite), "{key}: {d}");
    }
    assert!(
        ema["original"]["final_translation_cm_p90"]
            .as_f64()
            .is_some()
    );
    let (code, raw, err) = eval(&[
        "--raw-weights",
        "--ddim-spacing",
        "trailing",
        "--inference-steps",
        "100",
    ]);
    assert_eq!(code, Some(0), "{err}");
    assert_eq!(raw["weights"], "raw");
    assert_eq!(raw["sampling"]["ddim_spacing"], "trailing");
    assert!(
        raw["original"]["translation_cm"]
            .as_f64()
            .is_some_and(f64::is_finite)
    );
    assert_ne!(
        raw["original"]["translation_cm"],
        ema["original"]["translation_cm"]
    );
    let (code, _, err) = eval(&["--clip-sample", "false", "--ddim-spacing", "linspace"]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("explodes"), "{err}");
}

/// Issue #16: `--mask-channel` (with the other two options, FiLM and coordinate channels) trains
/// a policy that reads each view's validity mask as a 4th input channel (conv1 takes 3 + 1 + 2),
/// and `eval` feeds it the masks; with `--hole-augment` (issue #26), recorded in the checkpoint.
#[test]
fn mask_channel_trains_and_evaluates() {
    let bank = common::bank();
    let run = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    let out = bin()
        .args(["train", "--bank"])
        .arg(bank.path())
        .arg("--out")
        .arg(run.path())
        .args(["--steps", "2", "--batch", "2", "--mask-channel"])
        .args(["--film", "true", "--coord-channels", "true"])
        .args(["--hole-augment", "0.5"])
        .output()
        .unwrap_or_else(|e| panic!("{e}"));
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let meta: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run.path().join("step-00000002/checkpoint.json"))
            .unwrap_or_default(),
    )
    .unwrap_or_default();
    assert_eq!(meta["policy"]["mask_channel"], true);
    assert_eq!(meta["policy"]["film"], true);
    assert_eq!(meta["policy"]["coord_channels"], true);
    assert_eq!(meta["train"]["hole_augment"], 0.5);
    // A probability outside [0, 1] is a usage error.
    let bad = bin()
        .args(["train", "--bank"])
        .arg(bank.path())
        .arg("--out")
        .arg(run.path().join("bad"))
        .args(["--steps", "2", "--hole-augment", "1.5"])
        .output()
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(bad.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&bad.stderr).contains("--hole-augment must be a probability"),
        "{}",
        String::from_utf8_lossy(&bad.stderr)
    );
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
}
