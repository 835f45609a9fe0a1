//! `viewbank-train`: train OC-VLA++ policies on view banks and evaluate them open-loop.

mod cli;

use clap::Parser;
use std::process::ExitCode;

/// mimalloc instead of the system allocator: a training step allocates and frees megabytes of
/// tensors; glibc's malloc hands them back to the kernel and faults them in again each step.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> ExitCode {
    let args = cli::Cli::parse();
    match args.run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            if e.chain().any(|c| {
                c.downcast_ref::<std::io::Error>()
                    .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
            }) {
                return ExitCode::SUCCESS;
            }
            eprintln!("viewbank-train: error: {}", chain_message(&e));
            let usage = e.chain().any(|c| {
                c.downcast_ref::<viewbank_train::TrainError>()
                    .is_some_and(|t| t.is_usage())
            });
            ExitCode::from(if usage { 2 } else { 1 })
        }
    }
}

/// The error and its causes joined by ": ", each cause once: a cause whose text its parent
/// already shows (`{op} failed: {source}: path`) is not printed again.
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
