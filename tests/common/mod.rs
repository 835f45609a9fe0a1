//! Helpers shared by the CLI integration tests: running the binary, copying and corrupting the
//! fixture dataset in a temporary directory, and reading banks back.
//!
//! Nothing here writes into the working tree: datasets are copied into `tempfile` directories.

#![allow(dead_code)]

use serde_json::{Map, Value};
use std::collections::BTreeMap;
use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::Command;
pub mod math;
pub mod npz;
pub mod pq;

use viewbank::bank::{ShardHeader, read_shard_header};

/// The `viewbank` binary under test.
pub const BIN: &str = env!("CARGO_BIN_EXE_viewbank");

/// Frames in `fixtures/tabletop`.
pub const FIXTURE_FRAMES: usize = 6;
/// Size of every fixture frame.
pub const FIXTURE_W: usize = 96;
pub const FIXTURE_H: usize = 72;

/// `fixtures/tabletop` in the source tree (read only).
pub fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/tabletop")
}

/// A finished run of the binary.
#[derive(Debug)]
pub struct Run {
    pub code: i32,
    pub stdout: String,
    pub stderr: String,
}

impl Run {
    /// The non-empty lines of stderr.
    pub fn stderr_lines(&self) -> Vec<&str> {
        self.stderr
            .lines()
            .filter(|l| !l.trim().is_empty())
            .collect()
    }

    /// Panics (with both streams) unless the exit code is `code`.
    pub fn expect_code(&self, code: i32) -> &Self {
        assert_eq!(
            self.code, code,
            "expected exit code {code}, got {}\n--- stdout\n{}\n--- stderr\n{}",
            self.code, self.stdout, self.stderr
        );
        self
    }

    /// stdout parsed as JSON.
    pub fn json(&self) -> Value {
        serde_json::from_str(&self.stdout)
            .unwrap_or_else(|e| panic!("stdout is not JSON ({e}):\n{}", self.stdout))
    }
}

/// Runs `viewbank ARGS` with stdin, stdout and stderr not terminals.
pub fn viewbank<I, S>(args: I) -> Run
where
    I: IntoIterator<Item = S>,
    S: AsRef<OsStr>,
{
    viewbank_env(args, &[])
}

/// Runs `viewbank ARGS` with extra environment variables (Slurm's are removed unless given).
pub fn viewbank_env<I, S>(args: I, env: &[(&str, &str)]) -> Run
where
    I: IntoIterator<Item = S>,
    S: AsRef<OsStr>,
{
    let mut cmd = Command::new(BIN);
    cmd.args(args)
        .stdin(std::process::Stdio::null())
        .env_remove("SLURM_ARRAY_TASK_ID")
        .env_remove("SLURM_ARRAY_TASK_COUNT")
        .env_remove("SLURM_ARRAY_TASK_MIN")
        .env_remove("SLURM_JOB_ID")
        .env_remove("SLURM_CPUS_PER_TASK");
    for (k, v) in env {
        cmd.env(k, v);
    }
    let out = cmd.output().expect("running the viewbank binary");
    Run {
        code: out.status.code().unwrap_or(-1),
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    }
}

/// `viewbank generate DATASET --out OUT EXTRA...`.
pub fn generate(dataset: &Path, out: &Path, extra: &[&str]) -> Run {
    let mut args: Vec<&OsStr> = vec![
        OsStr::new("generate"),
        dataset.as_os_str(),
        OsStr::new("--out"),
        out.as_os_str(),
    ];
    args.extend(extra.iter().map(OsStr::new));
    viewbank(args)
}

/// `viewbank generate`, asserting exit code 0 and no temporary files in the bank.
pub fn generate_ok(dataset: &Path, out: &Path, extra: &[&str]) -> Run {
    let run = generate(dataset, out, extra);
    run.expect_code(0);
    assert_no_temp_files(out);
    run
}

/// `viewbank verify BANK` must accept the bank.
pub fn assert_verifies(bank: &Path) {
    let run = viewbank([OsStr::new("verify"), bank.as_os_str()]);
    run.expect_code(0);
    assert!(
        run.stdout.starts_with("ok: "),
        "verify printed {:?}",
        run.stdout
    );
}

/// Recursively copies a directory.
pub fn copy_dir(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).unwrap();
    for entry in std::fs::read_dir(src).unwrap() {
        let entry = entry.unwrap();
        let target = dst.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), &target).unwrap();
        }
    }
}

/// Copies `fixtures/tabletop` to `dir/ds` and returns that path.
pub fn copy_fixtures(dir: &Path) -> PathBuf {
    let ds = dir.join("ds");
    copy_dir(&fixtures(), &ds);
    ds
}

/// The raw lines of `frames.jsonl`.
pub fn manifest_lines(ds: &Path) -> Vec<String> {
    std::fs::read_to_string(ds.join("frames.jsonl"))
        .unwrap()
        .lines()
        .map(str::to_owned)
        .collect()
}

/// The frames of `frames.jsonl` as JSON objects.
pub fn read_manifest(ds: &Path) -> Vec<Map<String, Value>> {
    manifest_lines(ds)
        .iter()
        .filter(|l| !l.trim().is_empty())
        .map(|l| match serde_json::from_str(l).unwrap() {
            Value::Object(m) => m,
            other => panic!("not an object: {other}"),
        })
        .collect()
}

/// Writes frames as `frames.jsonl`, one compact JSON object a line.
pub fn write_manifest(ds: &Path, frames: &[Map<String, Value>]) {
    let text: String = frames
        .iter()
        .map(|f| format!("{}\n", Value::Object(f.clone())))
        .collect();
    std::fs::write(ds.join("frames.jsonl"), text).unwrap();
}

/// Applies `edit` to frame `index` (0-based) of the manifest.
pub fn edit_frame(ds: &Path, index: usize, edit: impl FnOnce(&mut Map<String, Value>)) {
    let mut frames = read_manifest(ds);
    edit(&mut frames[index]);
    write_manifest(ds, &frames);
}

/// `cameras.json` as JSON.
pub fn read_cameras(ds: &Path) -> Map<String, Value> {
    match serde_json::from_str(&std::fs::read_to_string(ds.join("cameras.json")).unwrap()).unwrap()
    {
        Value::Object(m) => m,
        other => panic!("not an object: {other}"),
    }
}

/// Writes `cameras.json` (pretty, one key a line).
pub fn write_cameras(ds: &Path, cameras: &Map<String, Value>) {
    let text = serde_json::to_string_pretty(&Value::Object(cameras.clone())).unwrap();
    std::fs::write(ds.join("cameras.json"), text + "\n").unwrap();
}

/// Applies `edit` to camera `name` of `cameras.json`.
pub fn edit_camera(ds: &Path, name: &str, edit: impl FnOnce(&mut Map<String, Value>)) {
    let mut cams = read_cameras(ds);
    let Some(Value::Object(cam)) = cams.get_mut(name) else {
        panic!("no camera {name}");
    };
    edit(cam);
    write_cameras(ds, &cams);
}

/// File names in a directory, sorted (empty when it does not exist).
pub fn file_names(dir: &Path) -> Vec<String> {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut names: Vec<String> = rd
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    names
}

/// Names of the `shard-*.safetensors` files in a bank, sorted.
pub fn shard_names(bank: &Path) -> Vec<String> {
    file_names(bank)
        .into_iter()
        .filter(|n| n.starts_with("shard-") && n.ends_with(".safetensors"))
        .collect()
}

/// No temporary file (`.NAME.tmp-PID`, or anything with `.tmp`) is left in the bank.
pub fn assert_no_temp_files(bank: &Path) {
    let temps: Vec<String> = file_names(bank)
        .into_iter()
        .filter(|n| n.contains(".tmp") || n.starts_with('.'))
        .collect();
    assert!(
        temps.is_empty(),
        "temporary files left in {}: {temps:?}",
        bank.display()
    );
}

/// Every file of a bank (name → bytes).
pub fn bank_bytes(bank: &Path) -> BTreeMap<String, Vec<u8>> {
    file_names(bank)
        .into_iter()
        .map(|n| {
            let bytes = std::fs::read(bank.join(&n)).unwrap();
            (n, bytes)
        })
        .collect()
}

/// Asserts that two banks hold the same files with the same bytes.
pub fn assert_same_bank(a: &Path, b: &Path) {
    let (fa, fb) = (bank_bytes(a), bank_bytes(b));
    assert_eq!(
        fa.keys().collect::<Vec<_>>(),
        fb.keys().collect::<Vec<_>>(),
        "banks hold different files"
    );
    for (name, bytes) in &fa {
        assert!(
            *bytes == fb[name],
            "{name} differs between {} and {}",
            a.display(),
            b.display()
        );
    }
}

/// Asserts that two banks made from different input files hold the same data: every shard's
/// tensors byte for byte and its metadata except `inputs_blake3` (which names the input
/// bytes, so it differs by design).
#[allow(dead_code)]
pub fn assert_same_bank_data(a: &Path, b: &Path) {
    let (na, nb) = (shard_names(a), shard_names(b));
    assert_eq!(na, nb, "banks hold different shards");
    for name in &na {
        let (sa, sb) = (Shard::open(&a.join(name)), Shard::open(&b.join(name)));
        let strip = |s: &Shard| {
            let mut m = s.header.metadata.clone();
            m.remove("inputs_blake3");
            m
        };
        assert_eq!(strip(&sa), strip(&sb), "{name}: metadata differs");
        assert_ne!(
            sa.header.metadata.get("inputs_blake3"),
            sb.header.metadata.get("inputs_blake3"),
            "{name}: the inputs differ, so must their digests"
        );
        let data = |s: &Shard| s.bytes[s.header.data_start as usize..].to_vec();
        assert!(data(&sa) == data(&sb), "{name}: tensor data differs");
    }
}

/// `index.json` of a bank.
pub fn read_index(bank: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(bank.join("index.json")).unwrap()).unwrap()
}

/// A shard read back: its header (via the library's reader) and bytes.
pub struct Shard {
    pub path: PathBuf,
    pub header: ShardHeader,
    pub bytes: Vec<u8>,
}

impl Shard {
    pub fn open(path: &Path) -> Shard {
        Shard {
            path: path.to_path_buf(),
            header: read_shard_header(path)
                .unwrap_or_else(|e| panic!("reading {}: {e}", path.display())),
            bytes: std::fs::read(path).unwrap(),
        }
    }

    /// `bank/shard-NNNNN.safetensors`.
    pub fn of(bank: &Path, s: usize) -> Shard {
        Shard::open(&bank.join(format!("shard-{s:05}.safetensors")))
    }

    /// The raw bytes of a tensor.
    pub fn raw(&self, name: &str) -> &[u8] {
        self.header
            .tensor_bytes(&self.bytes, name)
            .unwrap_or_else(|| panic!("no tensor {name} in {}", self.path.display()))
    }

    pub fn dtype(&self, name: &str) -> &'static str {
        self.header.tensors[name].dtype.name()
    }

    pub fn shape(&self, name: &str) -> Vec<usize> {
        self.header.tensors[name].shape.clone()
    }

    pub fn f64s(&self, name: &str) -> Vec<f64> {
        viewbank::bank::shard::read_f64s(self.raw(name))
    }

    pub fn f32s(&self, name: &str) -> Vec<f32> {
        viewbank::bank::shard::read_f32s(self.raw(name))
    }

    pub fn i64s(&self, name: &str) -> Vec<i64> {
        viewbank::bank::shard::read_i64s(self.raw(name))
    }

    /// A metadata value.
    pub fn meta(&self, key: &str) -> &str {
        self.header
            .metadata
            .get(key)
            .unwrap_or_else(|| panic!("no metadata {key} in {}", self.path.display()))
    }

    /// A metadata value parsed as JSON.
    pub fn meta_json(&self, key: &str) -> Value {
        serde_json::from_str(self.meta(key)).unwrap()
    }

    /// Frame `i`'s slice of a tensor whose first dimension is frames.
    pub fn frame_raw(&self, name: &str, i: usize) -> &[u8] {
        let raw = self.raw(name);
        let f = self.shape(name)[0];
        let per = raw.len() / f;
        &raw[i * per..(i + 1) * per]
    }

    /// The frame ids of the shard.
    pub fn frame_ids(&self) -> Vec<String> {
        serde_json::from_str(self.meta("frame_ids")).unwrap()
    }
}

/// Writes a 16-bit grayscale PNG.
pub fn write_depth_png(path: &Path, width: u32, height: u32, value: impl Fn(u32, u32) -> u16) {
    let img = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_fn(width, height, |x, y| {
        image::Luma([value(x, y)])
    });
    img.save(path).unwrap();
}

/// Writes an RGB8 PNG of one colour.
pub fn write_rgb_png(path: &Path, width: u32, height: u32) {
    let img = image::RgbImage::from_pixel(width, height, image::Rgb([200, 100, 50]));
    img.save(path).unwrap();
}

/// Reads a 16-bit depth PNG.
pub fn read_depth_png(path: &Path) -> image::ImageBuffer<image::Luma<u16>, Vec<u16>> {
    image::open(path).unwrap().into_luma16()
}

/// Runs `viewbank export BANK --to TO --out OUT --json [extra]`, expects exit 0 and returns
/// the summary.
#[allow(dead_code)]
pub fn export_json(bank: &Path, to: &str, out: &Path, extra: &[&str]) -> Value {
    let mut args = vec![
        "export".to_string(),
        bank.display().to_string(),
        "--to".into(),
        to.into(),
        "--out".into(),
        out.display().to_string(),
        "--json".into(),
    ];
    args.extend(extra.iter().map(|s| s.to_string()));
    let run = viewbank(&args);
    run.expect_code(0);
    run.json()
}

/// An export refused: exit `code`, one error line saying `words`, nothing under `out` and no
/// temporary directory left beside it.
#[allow(dead_code)]
pub fn assert_export_refused(run: &Run, code: i32, words: &str, out: &Path) {
    run.expect_code(code);
    let lines: Vec<&str> = run
        .stderr_lines()
        .into_iter()
        .filter(|l| l.starts_with("viewbank: error:"))
        .collect();
    assert_eq!(lines.len(), 1, "one error line: {}", run.stderr);
    assert!(lines[0].contains(words), "{lines:?} should say {words:?}");
    assert!(!out.exists(), "nothing under --out");
    let leftovers: Vec<_> = std::fs::read_dir(out.parent().unwrap())
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains("viewbank-export"))
        .collect();
    assert!(
        leftovers.is_empty(),
        "temporary directory left: {leftovers:?}"
    );
}
