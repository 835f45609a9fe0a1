//! Subcommands, one file each, and the exit-code policy.
//!
//! Exit codes: 0 success; 1 error (bad input, I/O, an invalid bank); 2 usage (bad flags or
//! settings); 3 finished, but some frames failed (recorded in the bank and the summary).

mod doctor;
mod export;
mod generate;
mod geometry;
mod index;
mod inspect;
mod lerobot_args;
mod model_args;
mod preview;
mod progress;
mod replace_views;
mod rlds_args;
mod values;
mod verify;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

/// Exit code of a successful run.
pub const EXIT_OK: u8 = 0;
/// Exit code of an error.
pub const EXIT_ERROR: u8 = 1;
/// Exit code of a usage error.
pub const EXIT_USAGE: u8 = 2;
/// Exit code of a run that finished with failed frames.
pub const EXIT_FRAMES_FAILED: u8 = 3;

/// Bounded-perturbation camera view banks for robot learning (OC-VLA++).
///
/// Exit codes: 0 success, 1 error, 2 usage error, 3 finished but some frames failed.
#[derive(Parser)]
#[command(name = "viewbank", version, about, long_about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    Generate(Box<generate::GenerateArgs>),
    Inspect(inspect::InspectArgs),
    Verify(verify::VerifyArgs),
    Index(index::IndexArgs),
    Geometry(geometry::GeometryArgs),
    Doctor(doctor::DoctorArgs),
    Preview(preview::PreviewArgs),
    Export(export::ExportArgs),
    ReplaceViews(replace_views::ReplaceViewsArgs),
}

/// Parses the command line, runs the subcommand and maps the outcome to an exit code.
pub fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            let code = if e.use_stderr() { EXIT_USAGE } else { EXIT_OK };
            let _ = e.print();
            return ExitCode::from(code);
        }
    };
    let result = match cli.command {
        Command::Generate(a) => a.run(),
        Command::Inspect(a) => a.run(),
        Command::Verify(a) => a.run(),
        Command::Index(a) => a.run(),
        Command::Geometry(a) => a.run(),
        Command::Doctor(a) => a.run(),
        Command::Preview(a) => a.run(),
        Command::Export(a) => a.run(),
        Command::ReplaceViews(a) => a.run(),
    };
    match result {
        Ok(code) => ExitCode::from(code),
        Err(err) => {
            if is_broken_pipe(&err) {
                return ExitCode::from(EXIT_OK);
            }
            eprintln!("viewbank: error: {}", one_line(&chain_message(&err)));
            let usage = err.chain().any(|c| {
                c.downcast_ref::<viewbank::Error>()
                    .is_some_and(viewbank::Error::is_usage)
            });
            ExitCode::from(if usage { EXIT_USAGE } else { EXIT_ERROR })
        }
    }
}

/// The error and its causes joined by `: `, skipping a cause whose text the message already
/// holds (an I/O error's own message names its cause).
fn chain_message(err: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in err.chain() {
        let text = cause.to_string();
        if out.contains(&text) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&text);
    }
    out
}

/// Joins the lines of a message (some decoders' errors span several) so that every error is
/// one line on stderr.
fn one_line(msg: &str) -> String {
    msg.lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .collect::<Vec<_>>()
        .join(" ")
}

fn is_broken_pipe(err: &anyhow::Error) -> bool {
    err.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|e| e.kind() == std::io::ErrorKind::BrokenPipe)
    })
}

/// Prints `value` as pretty JSON on stdout.
pub fn print_json(value: &impl serde::Serialize) -> anyhow::Result<()> {
    // Serialized first and written as bytes: through serde_json's writer a broken pipe would be
    // a serde_json::Error, whose source chain skips the io::Error `main` looks for.
    let mut text = serde_json::to_vec_pretty(value)?;
    text.push(b'\n');
    print_bytes(&text)
}

/// Writes text to stdout (a broken pipe surfaces as an error that `main` treats as success).
pub fn print_text(text: &str) -> anyhow::Result<()> {
    print_bytes(text.as_bytes())
}

/// Writes and flushes bytes to stdout; an I/O error (e.g. a broken pipe) is returned as is.
fn print_bytes(bytes: &[u8]) -> anyhow::Result<()> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    out.write_all(bytes)?;
    out.flush()?;
    Ok(())
}
