//! docs/CLI.md holds every subcommand's `--help` text; this test fails when they drift.
//! Regenerate with `VIEWBANK_BLESS=1 cargo test --test cli_docs`.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::PathBuf;
use std::process::Command;

const COMMANDS: &[&str] = &[
    "generate",
    "verify",
    "inspect",
    "index",
    "geometry",
    "doctor",
    "preview",
    "export",
    "replace-views",
];
const BEGIN: &str = "<!-- BEGIN GENERATED HELP -->";
const END: &str = "<!-- END GENERATED HELP -->";

fn help(cmd: &str) -> String {
    let o = Command::new(env!("CARGO_BIN_EXE_viewbank"))
        .args([cmd, "--help"])
        .env("COLUMNS", "100")
        .output()
        .unwrap();
    assert!(o.status.success());
    String::from_utf8(o.stdout).unwrap()
}

#[test]
fn cli_md_holds_the_current_help_text() {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("docs/CLI.md");
    let doc = std::fs::read_to_string(&path).unwrap();
    let mut generated = String::from("\n");
    for cmd in COMMANDS {
        generated.push_str(&format!(
            "### `viewbank {cmd}`\n\n```text\n{}```\n\n",
            help(cmd)
        ));
    }
    let (head, rest) = doc.split_once(BEGIN).expect("BEGIN marker");
    let (_, tail) = rest.split_once(END).expect("END marker");
    let expected = format!("{head}{BEGIN}{generated}{END}{tail}");
    if std::env::var_os("VIEWBANK_BLESS").is_some() {
        std::fs::write(&path, &expected).unwrap();
    } else {
        assert!(
            doc == expected,
            "docs/CLI.md is out of date with --help; run VIEWBANK_BLESS=1 cargo test --test cli_docs"
        );
    }
}
