//! `viewbank-train`: train and evaluate policies on view banks (commands land in later commits).

fn main() -> std::process::ExitCode {
    eprintln!("viewbank-train: the train and eval commands are not implemented yet");
    std::process::ExitCode::FAILURE
}
