//! Finding and loading the ONNX Runtime shared library (`ort` with `load-dynamic`).
//!
//! Search order: `--ort-lib PATH`, the `ORT_DYLIB_PATH` environment variable, the project's own
//! `.venv` (made by `scripts/setup-venv.sh`; looked up in the working directory and in the
//! source tree the binary was built from), then the `onnxruntime` package of `python3`. The
//! library is loaded with `ort::init_from`, which returns an error instead of panicking; a
//! missing or wrong library is an error that lists the places tried and the install command.
//!
//! ONNX Runtime's own log lines go through viewbank's logger ([`show_ort_log`]): off by default,
//! because every failure it would log also comes back as an error that viewbank reports once
//! (stderr stays one line per problem); with `--verbose` its warnings and errors are printed as
//! `viewbank: onnxruntime warning: MESSAGE [SOURCE LOCATION]`, one line each.

use crate::error::{Error, Result};
use ort::logging::LogLevel;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::sync::atomic::{AtomicBool, Ordering};

/// The one command that installs the runtime the CLI loads.
pub const INSTALL_HINT: &str = "bash scripts/setup-venv.sh   (installs onnxruntime==1.31.1 into .venv; for CUDA: .venv/bin/pip install onnxruntime-gpu==1.31.1)";

/// Execution providers that `doctor` reports on.
pub const PROVIDERS: [&str; 5] = [
    "CPUExecutionProvider",
    "CUDAExecutionProvider",
    "TensorrtExecutionProvider",
    "ROCMExecutionProvider",
    "AzureExecutionProvider",
];

/// What was found and loaded.
#[derive(Clone, Debug, serde::Serialize)]
pub struct RuntimeInfo {
    /// Path of the loaded `libonnxruntime.so`.
    pub library: PathBuf,
    /// Where it was found (`--ort-lib`, `ORT_DYLIB_PATH`, `.venv`, `python3`).
    pub found_via: String,
    /// Version from the library's file name (`libonnxruntime.so.1.31.1` → `1.31.1`).
    pub version: Option<String>,
    /// ONNX Runtime's own build string.
    pub build_info: String,
    /// Each known provider and whether this build has it.
    pub providers: Vec<(String, bool)>,
}

/// A loaded runtime with its one process-wide environment.
#[derive(Clone)]
pub struct OrtRuntime {
    /// The process-wide ONNX Runtime environment.
    pub env: ort::environment::Environment,
    /// What was loaded, for `doctor` and errors.
    pub info: RuntimeInfo,
}

static RUNTIME: OnceLock<std::result::Result<OrtRuntime, String>> = OnceLock::new();

/// Whether ONNX Runtime's log lines reach stderr (see [`show_ort_log`]).
static SHOW_ORT_LOG: AtomicBool = AtomicBool::new(false);

/// Shows (`true`) or hides (`false`, the default) ONNX Runtime's own warnings and errors on
/// stderr. Process-wide, like the runtime; call it before loading a model, since a session
/// takes its log level from the environment when it is created.
pub fn show_ort_log(show: bool) {
    SHOW_ORT_LOG.store(show, Ordering::Relaxed);
    if let Some(Ok(rt)) = RUNTIME.get() {
        rt.env.set_log_level(ort_log_level(show));
    }
}

/// The environment's level: warnings and up when shown, else only what precedes a crash.
fn ort_log_level(show: bool) -> LogLevel {
    if show {
        LogLevel::Warning
    } else {
        LogLevel::Fatal
    }
}

/// The logger handed to ONNX Runtime: one line per message on stderr, only when shown.
fn ort_log_line(level: LogLevel, _category: &str, _id: &str, location: &str, message: &str) {
    if !SHOW_ORT_LOG.load(Ordering::Relaxed) || level < LogLevel::Warning {
        return;
    }
    let name = match level {
        LogLevel::Warning => "warning",
        LogLevel::Error => "error",
        _ => "fatal",
    };
    let message = message.split_whitespace().collect::<Vec<_>>().join(" ");
    eprintln!("viewbank: onnxruntime {name}: {message} [{location}]");
}

impl OrtRuntime {
    /// Loads the runtime once per process (later calls return the same runtime, whatever
    /// `explicit` says: ONNX Runtime allows one environment per process).
    pub fn get(explicit: Option<&Path>) -> Result<OrtRuntime> {
        RUNTIME
            .get_or_init(|| load(explicit))
            .clone()
            .map_err(|msg| Error::Runtime { msg })
    }
}

/// Candidate library locations in search order, with how each was found.
pub fn candidates(explicit: Option<&Path>) -> Vec<(String, PathBuf)> {
    let mut out = Vec::new();
    if let Some(p) = explicit {
        out.push(("--ort-lib".to_string(), p.to_path_buf()));
    }
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
        out.push(("ORT_DYLIB_PATH".to_string(), PathBuf::from(p)));
    }
    let mut venvs = Vec::new();
    if let Ok(cwd) = std::env::current_dir() {
        venvs.push(cwd.join(".venv"));
    }
    venvs.push(Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv"));
    venvs.dedup();
    for venv in venvs {
        match venv_library(&venv) {
            Some(lib) => out.push((".venv".to_string(), lib)),
            None => out.push((
                ".venv".to_string(),
                venv.join("lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so*"),
            )),
        }
    }
    match python_library() {
        Some(lib) => out.push(("python3".to_string(), lib)),
        None => out.push((
            "python3".to_string(),
            PathBuf::from("python3 -c 'import onnxruntime' (not importable)"),
        )),
    }
    out
}

/// `VENV/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so*`.
fn venv_library(venv: &Path) -> Option<PathBuf> {
    let lib = venv.join("lib");
    let mut pythons: Vec<PathBuf> = std::fs::read_dir(&lib)
        .ok()?
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("python3"))
        })
        .collect();
    pythons.sort();
    pythons
        .into_iter()
        .find_map(|py| capi_library(&py.join("site-packages/onnxruntime/capi")))
}

/// The versioned `libonnxruntime.so.X.Y.Z` in a wheel's `capi` directory.
fn capi_library(capi: &Path) -> Option<PathBuf> {
    let mut libs: Vec<PathBuf> = std::fs::read_dir(capi)
        .ok()?
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name().and_then(|n| n.to_str()).is_some_and(|n| {
                n.starts_with("libonnxruntime.so")
                    || n.starts_with("libonnxruntime.") && n.ends_with(".dylib")
            })
        })
        .collect();
    libs.sort();
    libs.pop()
}

fn python_library() -> Option<PathBuf> {
    let out = std::process::Command::new("python3")
        .args([
            "-c",
            "import onnxruntime, os; print(os.path.dirname(onnxruntime.__file__))",
        ])
        .stderr(std::process::Stdio::null())
        .output()
        .ok()?;
    if !out.status.success() {
        return None;
    }
    let dir = String::from_utf8(out.stdout).ok()?;
    capi_library(&Path::new(dir.trim()).join("capi"))
}

/// `1.31.1` from `libonnxruntime.so.1.31.1`.
pub fn version_from_file_name(path: &Path) -> Option<String> {
    let name = path.file_name()?.to_str()?;
    let v = name.strip_prefix("libonnxruntime.so.")?;
    (!v.is_empty() && v.chars().all(|c| c.is_ascii_digit() || c == '.')).then(|| v.to_string())
}

fn load(explicit: Option<&Path>) -> std::result::Result<OrtRuntime, String> {
    let mut tried = Vec::new();
    for (via, path) in candidates(explicit) {
        if !path.is_file() {
            tried.push(format!("  {via}: {} (not found)", path.display()));
            // An explicit choice that does not exist is an error, not a reason to look elsewhere.
            if via == "--ort-lib" || via == "ORT_DYLIB_PATH" {
                return Err(not_found(&tried));
            }
            continue;
        }
        match ort::init_from(&path) {
            Ok(builder) => {
                let env = builder
                    .with_name("viewbank")
                    .with_telemetry(false)
                    .with_logger(std::sync::Arc::new(ort_log_line))
                    .build()
                    .map_err(|e| {
                        format!(
                            "ONNX Runtime at {} loaded but would not start: {e}",
                            path.display()
                        )
                    })?;
                env.set_log_level(ort_log_level(SHOW_ORT_LOG.load(Ordering::Relaxed)));
                let providers = provider_availability();
                let info = RuntimeInfo {
                    version: version_from_file_name(&path),
                    library: path,
                    found_via: via,
                    build_info: ort::info().to_string(),
                    providers,
                };
                return Ok(OrtRuntime { env, info });
            }
            Err(e) => {
                tried.push(format!(
                    "  {via}: {} (not a usable ONNX Runtime ≥ 1.31: {e})",
                    path.display()
                ));
                if via == "--ort-lib" || via == "ORT_DYLIB_PATH" {
                    return Err(not_found(&tried));
                }
            }
        }
    }
    Err(not_found(&tried))
}

fn not_found(tried: &[String]) -> String {
    format!(
        "ONNX Runtime library not found or not loadable; places tried, in order:\n{}\ninstall it with: {INSTALL_HINT}",
        tried.join("\n")
    )
}

macro_rules! named_ep {
    ($name:ident, $s:expr) => {
        struct $name;
        impl ort::ep::ExecutionProvider for $name {
            const NAME: &'static str = $s;
            fn register(&self, _b: &mut ort::session::builder::SessionBuilder) -> ort::Result<()> {
                Err(ort::Error::new("availability probe only"))
            }
        }
    };
}
named_ep!(EpCpu, "CPUExecutionProvider");
named_ep!(EpCuda, "CUDAExecutionProvider");
named_ep!(EpTrt, "TensorrtExecutionProvider");
named_ep!(EpRocm, "ROCMExecutionProvider");
named_ep!(EpAzure, "AzureExecutionProvider");

/// Whether each of [`PROVIDERS`] is compiled into the loaded library.
fn provider_availability() -> Vec<(String, bool)> {
    use ort::ep::ExecutionProvider;
    let checks = [
        EpCpu::is_available(),
        EpCuda::is_available(),
        EpTrt::is_available(),
        EpRocm::is_available(),
        EpAzure::is_available(),
    ];
    PROVIDERS
        .iter()
        .zip(checks)
        .map(|(n, ok)| (n.to_string(), ok.unwrap_or(false)))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn versions_from_names() {
        assert_eq!(
            version_from_file_name(Path::new("/x/libonnxruntime.so.1.31.1")).as_deref(),
            Some("1.31.1")
        );
        assert_eq!(
            version_from_file_name(Path::new("/x/libonnxruntime.so")),
            None
        );
    }
}
