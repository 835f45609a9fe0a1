//! `viewbank doctor`.

use super::{EXIT_OK, print_json, print_text};
use anyhow::Context;
use clap::Args;
use serde::Serialize;
use std::path::PathBuf;
use viewbank::moge::{Device, ExportFlavour, MogeModel, OrtRuntime, RuntimeInfo};

/// Report the ONNX Runtime this machine would use: the library found (and where), its
/// version, and the execution providers it has; with --model, also how that MoGe-2 export is
/// run (its precision, whether its input size and batch axis are fixed, whether it takes
/// num_tokens); and whether the ffmpeg tool that LeRobot video features need is installed (it
/// is reported, not required). Exit code 1 when no runtime is found, with the places tried and the command
/// that installs it, or when the model does not load.
///
/// Example: viewbank doctor --model fixtures/models/plane_fp16.onnx --json
#[derive(Args, Debug)]
pub struct DoctorArgs {
    /// ONNX Runtime shared library to check instead of searching.
    #[arg(long, value_name = "PATH")]
    pub ort_lib: Option<PathBuf>,
    /// A MoGe-2 ONNX model to load (on the CPU) and describe.
    #[arg(long, value_name = "PATH.onnx")]
    pub model: Option<PathBuf>,
    /// Also print ONNX Runtime's own warnings and errors on stderr, one line each.
    #[arg(long)]
    pub verbose: bool,
    /// Print the report as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

/// How a model is run, as `doctor` reports it.
#[derive(Serialize)]
struct ModelReport {
    path: PathBuf,
    /// `fp32`, `fp16`, or each tensor's precision when they differ.
    precision: String,
    /// `dynamic` or `WxH (fixed by the export)`.
    input_size: String,
    /// `dynamic` or `1 (fixed by the export)`.
    batch: String,
    /// `input` or `fixed by the export`.
    num_tokens: String,
}

impl ModelReport {
    fn new(path: PathBuf, f: &ExportFlavour) -> ModelReport {
        const FIXED: &str = "fixed by the export";
        ModelReport {
            path,
            precision: f.precision.label(),
            input_size: f
                .fixed_size
                .map_or("dynamic".into(), |(w, h)| format!("{w}x{h} ({FIXED})")),
            batch: if f.fixed_batch {
                format!("1 ({FIXED})")
            } else {
                "dynamic".into()
            },
            num_tokens: if f.has_num_tokens {
                "input".into()
            } else {
                FIXED.into()
            },
        }
    }

    fn text(&self) -> String {
        let size = if self.input_size == "dynamic" {
            "dynamic: each frame at its source size, or --model-max-side N".to_string()
        } else {
            format!(
                "{}: frames are resized to it, K scaled per axis (the aspect may change)",
                self.input_size
            )
        };
        let batch = if self.batch == "dynamic" {
            "dynamic: --batch frames of one size per run".to_string()
        } else {
            format!("{}: one frame per run", self.batch)
        };
        let tokens = if self.num_tokens == "input" {
            "input: --num-tokens / --resolution-level".to_string()
        } else {
            "fixed by the export (no num_tokens input; --num-tokens is ignored)".to_string()
        };
        format!(
            "model                {}\n  precision          {}\n  input size         {size}\n  batch              {batch}\n  num_tokens         {tokens}\n",
            self.path.display(),
            self.precision
        )
    }
}

/// The JSON report: the runtime's fields, and `model` when one was given.
#[derive(Serialize)]
struct Report<'a> {
    #[serde(flatten)]
    runtime: &'a RuntimeInfo,
    #[serde(skip_serializing_if = "Option::is_none")]
    model: Option<ModelReport>,
    /// `ffmpeg -version`'s first line, or `null` when it cannot be run (LeRobot videos need it).
    ffmpeg: Option<String>,
}

impl DoctorArgs {
    /// Runs the subcommand.
    pub fn run(self) -> anyhow::Result<u8> {
        viewbank::moge::show_ort_log(self.verbose);
        let rt = OrtRuntime::get(self.ort_lib.as_deref())?;
        let model = match &self.model {
            Some(path) => {
                let m = MogeModel::load(&rt, path, Device::Cpu, 1)
                    .with_context(|| format!("loading the MoGe-2 model {}", path.display()))?;
                Some(ModelReport::new(path.clone(), m.flavour()))
            }
            None => None,
        };
        let info = &rt.info;
        let ffmpeg = viewbank::input::video::ffmpeg_version();
        if self.json {
            print_json(&Report {
                runtime: info,
                model,
                ffmpeg: ffmpeg.as_ref().ok().cloned(),
            })?;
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
            s.push_str(&format!(
                "ffmpeg (LeRobot video) {}\n",
                match &ffmpeg {
                    Ok(v) => v.clone(),
                    Err(e) => format!("not found: {e}"),
                }
            ));
            if let Some(m) = &model {
                s.push_str(&m.text());
            }
            print_text(&s)?;
        }
        Ok(EXIT_OK)
    }
}
