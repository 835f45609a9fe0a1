//! The `viewbank` command line. Thin: parsing and reporting live in `cli/`, the work in the
//! library.

mod cli;

fn main() -> std::process::ExitCode {
    cli::main()
}
