//! Keeping a dataset's files inside the dataset: relative paths that cannot leave the
//! directory ([`resolve`]), resolved files that cannot escape through links ([`Confinement`]),
//! and whole-file reads that refuse a FIFO or device instead of hanging ([`read_regular`]).
//! Every input format uses these.

use crate::error::{Error, Result};
use std::path::{Component, Path, PathBuf};

/// Refuses paths that resolve (through symbolic links, `..` after a linked directory, ...)
/// outside the canonical dataset directory. A path that does not exist is left to the "file
/// not found" check before any work. Directories are resolved once each (a manifest's frames
/// share a few), so a frame costs one `lstat` unless its file is itself a link.
pub struct Confinement {
    root: PathBuf,
    dirs: std::collections::HashMap<PathBuf, Option<PathBuf>>,
}

impl Confinement {
    pub fn new(root: &Path) -> Result<Confinement> {
        Ok(Confinement {
            root: std::fs::canonicalize(root).map_err(|e| Error::io("resolving", root, e))?,
            dirs: std::collections::HashMap::new(),
        })
    }

    /// The canonical dataset directory.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Where `path` really is when that is outside the dataset (`None`: inside, or it does
    /// not exist).
    pub fn escape(&mut self, path: &Path) -> Option<PathBuf> {
        let (Some(parent), Some(name)) = (path.parent(), path.file_name()) else {
            return None;
        };
        let real = match std::fs::symlink_metadata(path) {
            Err(_) => return None,
            Ok(m) if m.file_type().is_symlink() => std::fs::canonicalize(path).ok(),
            Ok(_) => {
                let dir = self
                    .dirs
                    .entry(parent.to_path_buf())
                    .or_insert_with(|| std::fs::canonicalize(parent).ok());
                dir.as_ref().map(|d| d.join(name))
            }
        };
        real.filter(|real| !real.starts_with(&self.root))
    }

    /// [`Confinement::escape`] as an error message naming the path, where it resolves and the
    /// dataset directory.
    pub fn check(&mut self, path: &Path) -> std::result::Result<(), String> {
        match self.escape(path) {
            Some(real) => Err(format!(
                "{} resolves to {}, outside the dataset directory {}",
                path.display(),
                real.display(),
                self.root.display()
            )),
            None => Ok(()),
        }
    }
}

/// Reads a whole regular file (a FIFO, device or directory is an error, not a hang).
pub fn read_regular(path: &Path) -> Result<Vec<u8>> {
    let mut file = crate::fsio::open_regular(path).map_err(|msg| Error::Dataset {
        msg: format!("cannot read: {msg}"),
        path: path.to_path_buf(),
    })?;
    let mut bytes = Vec::new();
    std::io::Read::read_to_end(&mut file, &mut bytes).map_err(|e| Error::io("reading", path, e))?;
    Ok(bytes)
}

/// Resolves a dataset-relative path; absolute paths and paths that leave the directory are errors.
pub fn resolve(root: &Path, rel: &str) -> std::result::Result<PathBuf, String> {
    let p = Path::new(rel);
    let mut depth = 0i32;
    for c in p.components() {
        match c {
            Component::Prefix(_) | Component::RootDir => {
                return Err(format!(
                    "path `{rel}` is absolute; paths must be relative to the dataset directory"
                ));
            }
            Component::ParentDir => {
                depth -= 1;
                if depth < 0 {
                    return Err(format!("path `{rel}` leaves the dataset directory"));
                }
            }
            Component::Normal(_) => depth += 1,
            Component::CurDir => {}
        }
    }
    if rel.is_empty() || depth == 0 {
        return Err(format!("path `{rel}` names no file"));
    }
    Ok(root.join(p))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resolve_rejects_escapes() {
        let root = Path::new("/data");
        assert!(resolve(root, "a/b.png").is_ok());
        assert!(resolve(root, "a/../b.png").is_ok());
        assert!(resolve(root, "../b.png").unwrap_err().contains("leaves"));
        assert!(resolve(root, "a/../../b.png").is_err());
        assert!(
            resolve(root, "/etc/passwd")
                .unwrap_err()
                .contains("absolute")
        );
        assert!(resolve(root, "").is_err());
    }
}
