//! `viewbank doctor`.

use super::{EXIT_OK, print_json, print_text};
use clap::Args;
use std::path::PathBuf;
use viewbank::moge::OrtRuntime;

/// Report the ONNX Runtime this machine would use: the library found (and where), its
/// version, and the execution providers it has. Exit code 1 when none is found, with the places
/// tried and the command that installs it.
#[derive(Args, Debug)]
pub struct DoctorArgs {
    /// ONNX Runtime shared library to check instead of searching.
    #[arg(long, value_name = "PATH")]
    pub ort_lib: Option<PathBuf>,
    /// Print the report as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

impl DoctorArgs {
    /// Runs the subcommand.
    pub fn run(self) -> anyhow::Result<u8> {
        let rt = OrtRuntime::get(self.ort_lib.as_deref())?;
        let info = &rt.info;
        if self.json {
            print_json(info)?;
        } else {
            let mut s = format!(
                "onnxruntime library  {} (found via {})\nversion              {}\nbuild                {}\nexecution providers\n",
                info.library.display(),
                info.found_via,
                info.version
                    .as_deref()
                    .unwrap_or("unknown (file name has no version)"),
                info.build_info
            );
            for (name, ok) in &info.providers {
                s.push_str(&format!(
                    "  {name:<28} {}\n",
                    if *ok { "available" } else { "not available" }
                ));
            }
            print_text(&s)?;
        }
        Ok(EXIT_OK)
    }
}
