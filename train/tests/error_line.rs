//! Issue #23 item 13: an error is one line that says each cause once (an I/O error's text was
//! printed twice: once in the error's own message, once more as its source).

use std::process::Command;

#[test]
fn an_error_names_each_cause_once() {
    let tmp = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    let missing = tmp.path().join("no-such-bank");
    let out = Command::new(env!("CARGO_BIN_EXE_viewbank-train"))
        .args(["train", "--bank"])
        .arg(&missing)
        .arg("--out")
        .arg(tmp.path().join("run"))
        .output()
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(out.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&out.stderr);
    let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "{stderr}");
    let line = lines[0];
    assert!(
        line.starts_with("viewbank-train: error: ") && line.contains("index.json"),
        "{line}"
    );
    let cause = "No such file or directory";
    assert_eq!(
        line.matches(cause).count(),
        1,
        "printed more than once: {line}"
    );
}
