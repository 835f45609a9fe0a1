//! `viewbank generate` as a command: output streams (`--json`, `--quiet`, progress on a terminal,
//! a closed stdout), worker threads, and flag validation (usage errors, exit 2).
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use serde_json::json;
use std::path::Path;

const SHARD0: &str = "shard-00000.safetensors";

#[test]
fn json_summary_goes_to_stdout() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    let run = generate_ok(&fixtures(), &bank, &["--json"]);
    let s = run.json();
    assert_eq!(s["status"], "ok");
    assert_eq!(s["partition"], "0/1");
    assert_eq!(s["manifest_frames"], 6);
    assert_eq!(s["shards_in_partition"], 1);
    assert_eq!(s["shards_written"], 1);
    assert_eq!(s["shards_kept"], 0);
    assert_eq!(s["frames_processed"], 6);
    assert_eq!(s["frames_written"], 6);
    assert_eq!(s["frames_failed"], 0);
    assert_eq!(s["failed"], json!([]));
    assert_eq!(s["views_written"], 60);
    assert_eq!(
        s["bytes_written"],
        std::fs::metadata(bank.join(SHARD0)).unwrap().len()
    );
    assert_eq!(s["index_written"], true);
    assert!(s["elapsed_s"].as_f64().unwrap() > 0.0);
    assert!(s["views_per_s"].as_f64().unwrap() > 0.0);
    // The human summary stays on stderr.
    assert!(run.stderr.contains("6 frames written"));
}

#[test]
fn worker_threads_follow_the_task_cores_and_the_output_size() {
    let tmp = tempfile::tempdir().unwrap();
    let slurm = [("SLURM_JOB_ID", "7"), ("SLURM_CPUS_PER_TASK", "3")];
    let cases: [(&[&str], u64); 3] = [
        // Full size: one core is left to the writer.
        (&[], 2),
        // A quarter of the pixels: rendering dominates, every core renders.
        (&["--resize", "48x36"], 3),
        (&["--threads", "5"], 5),
    ];
    for (i, (extra, expected)) in cases.into_iter().enumerate() {
        let bank = tmp.path().join(format!("bank{i}"));
        let mut args: Vec<std::ffi::OsString> = vec![
            "generate".into(),
            fixtures().into(),
            "--out".into(),
            bank.into(),
            "--json".into(),
        ];
        args.extend(extra.iter().map(Into::into));
        let run = viewbank_env(&args, &slurm);
        run.expect_code(0);
        assert_eq!(run.json()["worker_threads"], expected, "{extra:?}");
    }
}

#[test]
fn quiet_prints_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let run = generate_ok(&fixtures(), &tmp.path().join("a"), &["--quiet"]);
    assert_eq!((run.stdout.as_str(), run.stderr.as_str()), ("", ""));
    let run = generate_ok(&fixtures(), &tmp.path().join("b"), &["-q"]);
    assert_eq!((run.stdout.as_str(), run.stderr.as_str()), ("", ""));
    // --quiet --json: the JSON summary only.
    let run = generate_ok(&fixtures(), &tmp.path().join("c"), &["--quiet", "--json"]);
    assert_eq!(run.stderr, "");
    assert_eq!(run.json()["frames_written"], 6);
    // Failed frames are not reported on stderr either.
    let run = generate(
        &fixtures(),
        &tmp.path().join("d"),
        &["--quiet", "--min-coverage", "0.99", "--max-attempts", "10"],
    );
    run.expect_code(3);
    assert_eq!((run.stdout.as_str(), run.stderr.as_str()), ("", ""));
}

#[test]
fn invalid_flags_are_usage_errors() {
    let tmp = tempfile::tempdir().unwrap();
    // (flags, a word the message must contain)
    let cases: &[(&[&str], &str)] = &[
        (&["--max-translation", "-0.1"], "--max-translation"),
        (&["--min-translation", "-1"], "--min-translation"),
        (&["--max-rotation", "-5"], "--max-rotation"),
        (&["--min-rotation", "-1"], "--min-rotation"),
        (&["--max-translation", "inf"], "--max-translation"),
        (&["--max-translation", "NaN"], "--max-translation"),
        (
            &["--min-translation", "0.2", "--max-translation", "0.1"],
            "--min-translation",
        ),
        (
            &["--min-rotation", "5", "--max-rotation", "2"],
            "--min-rotation",
        ),
        (&["--max-rotation", "181"], "--max-rotation"),
        (&["--min-coverage", "1.01"], "--min-coverage"),
        (&["--min-coverage=-0.1"], "--min-coverage"),
        (&["--min-coverage", "-0.1"], "-0"),
        (&["--min-coverage", "NaN"], "--min-coverage"),
        (&["--min-coverage", "abc"], "--min-coverage"),
        (&["--views", "0"], "--views"),
        (&["--views", "-1"], "-1"),
        (&["--max-attempts", "5"], "--max-attempts"),
        (&["--frames-per-shard", "0"], "--frames-per-shard"),
        (&["--partition", "2/2"], "--partition"),
        (&["--partition", "0/0"], "--partition"),
        (&["--partition", "abc"], "--partition"),
        (&["--partition", "1"], "--partition"),
        (&["--partition", "x/2"], "--partition"),
        (&["--partition", "1/y"], "--partition"),
        (&["--partition", "slurm"], "SLURM_ARRAY_TASK_ID"),
        (&["--resize", "0x10"], "--resize"),
        (&["--resize", "10x0"], "--resize"),
        (&["--resize", "12"], "--resize"),
        (&["--resize", "axb"], "--resize"),
        (&["--resize", "10x"], "--resize"),
        (&["--resize=-4x4"], "--resize"),
        (&["--seed", "-1"], "-1"),
        (&["--threads", "many"], "--threads"),
        (&["--no-such-flag"], "--no-such-flag"),
    ];
    for (i, (flags, word)) in cases.iter().enumerate() {
        let bank = tmp.path().join(format!("bank{i}"));
        let run = generate(&fixtures(), &bank, flags);
        assert_eq!(
            run.code, 2,
            "{flags:?}: exit {}; stderr: {}",
            run.code, run.stderr
        );
        assert!(run.stdout.is_empty(), "{flags:?}: stdout {}", run.stdout);
        assert!(
            run.stderr.contains(word),
            "{flags:?}: message lacks {word:?}: {}",
            run.stderr
        );
        assert!(shard_names(&bank).is_empty(), "{flags:?} wrote shards");
    }
    // Bad settings are caught before the output directory is touched.
    for (i, (flags, _)) in cases.iter().enumerate() {
        assert!(
            !tmp.path().join(format!("bank{i}")).exists(),
            "{flags:?} created --out"
        );
    }
    // Missing operands are usage errors too.
    viewbank(["generate", "fixtures/tabletop"]).expect_code(2);
    viewbank(["generate"]).expect_code(2);
    viewbank(Vec::<&str>::new()).expect_code(2);
    viewbank(["frobnicate"]).expect_code(2);
    // --help and --version succeed on stdout.
    let help = viewbank(["generate", "--help"]);
    help.expect_code(0);
    for flag in [
        "--out",
        "--views",
        "--min-coverage",
        "--max-attempts",
        "--max-translation",
        "--min-translation",
        "--max-rotation",
        "--min-rotation",
        "--seed",
        "--frames-per-shard",
        "--resize",
        "--partition",
        "--threads",
        "--overwrite",
        "--fail-fast",
        "--strict-manifest",
        "--quiet",
        "--json",
    ] {
        assert!(help.stdout.contains(flag), "--help lacks {flag}");
    }
    let v = viewbank(["--version"]);
    v.expect_code(0);
    assert!(v.stdout.contains(env!("CARGO_PKG_VERSION")));
}

#[test]
fn a_missing_dataset_is_an_error() {
    let tmp = tempfile::tempdir().unwrap();
    let missing = tmp.path().join("nope");
    let run = generate(&missing, &tmp.path().join("bank"), &["--quiet"]);
    run.expect_code(1);
    assert_eq!(run.stderr_lines().len(), 1);
    assert!(run.stderr.contains("cameras.json"), "{}", run.stderr);
}

#[test]
fn a_closed_stdout_is_not_an_error() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    generate_ok(&fixtures(), &bank, &["-q"]);
    for args in [
        vec!["inspect", "--json"],
        vec!["inspect"],
        vec!["verify", "--json"],
    ] {
        let mut child = std::process::Command::new(BIN)
            .args(&args[..1])
            .arg(&bank)
            .args(&args[1..])
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        drop(child.stdout.take()); // the reader goes away before anything is written
        let out = child.wait_with_output().unwrap();
        assert_eq!(
            out.status.code(),
            Some(0),
            "{args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(
            out.stderr.is_empty(),
            "{args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
}

/// Runs `viewbank ARGS` on a pseudo-terminal (util-linux `script`) and returns what it showed.
#[cfg(target_os = "linux")]
fn on_a_terminal(args: &[&str]) -> String {
    let script = Path::new("/usr/bin/script");
    assert!(
        script.exists(),
        "this test needs util-linux `script` for a pseudo-terminal"
    );
    let mut cmd = vec![BIN.to_string()];
    cmd.extend(args.iter().map(|a| format!("'{a}'")));
    let out = std::process::Command::new(script)
        .args(["-qfec", &cmd.join(" "), "/dev/null"])
        .stdin(std::process::Stdio::null())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

#[cfg(target_os = "linux")]
#[test]
fn a_progress_bar_on_a_terminal_plain_lines_otherwise() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = fixtures();
    let (ds, a, b) = (
        ds.to_str().unwrap(),
        tmp.path().join("a"),
        tmp.path().join("b"),
    );
    let flags = ["--resize", "320x240", "--min-coverage", "0"];
    let mut args = vec!["generate", ds, "--out", a.to_str().unwrap()];
    args.extend(flags);
    let shown = on_a_terminal(&args);
    for needle in [
        "frames",
        "views/s",
        "ETA",
        "\x1b[",
        "6 frames written (60 views)",
    ] {
        assert!(
            shown.contains(needle),
            "terminal output lacks {needle:?}: {shown:?}"
        );
    }
    args.push("--quiet");
    args[3] = b.to_str().unwrap();
    assert_eq!(on_a_terminal(&args), "");
    // Not a terminal: plain lines, no escape sequences.
    let run = generate_ok(&fixtures(), &tmp.path().join("c"), &flags);
    assert!(!run.stderr.contains('\x1b'), "{:?}", run.stderr);
    assert!(
        run.stderr
            .contains("viewbank: wrote shard-00000.safetensors"),
        "{}",
        run.stderr
    );
}
