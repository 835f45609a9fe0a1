//! Reading LeRobot's parquet files through the `parquet` crate's row API: only the named
//! columns (a projection), and only the row groups whose `index` statistics meet the rows
//! asked for (so a partition task decodes its own rows, not the dataset's).

use crate::error::{Error, Result};
use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::file::statistics::Statistics;
use parquet::record::{Field, Row};
use parquet::schema::types::Type;
use std::fs::File;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// One parquet file, opened (its footer read).
pub struct Table {
    path: PathBuf,
    reader: SerializedFileReader<File>,
}

impl Table {
    /// Opens `path` and reads its footer; anything but a regular file (a FIFO, a device, a
    /// directory) is refused without blocking.
    pub fn open(path: &Path) -> Result<Table> {
        let file: File = crate::fsio::open_regular(path).map_err(|msg| Error::Dataset {
            msg: format!("cannot read parquet file: {msg}"),
            path: path.to_path_buf(),
        })?;
        let reader = SerializedFileReader::new(file).map_err(|e| Error::Dataset {
            msg: format!("not a readable parquet file ({e})"),
            path: path.to_path_buf(),
        })?;
        Ok(Table {
            path: path.to_path_buf(),
            reader,
        })
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Rows in the file.
    pub fn num_rows(&self) -> u64 {
        self.reader.metadata().file_metadata().num_rows().max(0) as u64
    }

    /// Names of the top-level columns.
    pub fn columns(&self) -> Vec<String> {
        self.root()
            .get_fields()
            .iter()
            .map(|f| f.name().to_string())
            .collect()
    }

    fn root(&self) -> &Type {
        self.reader.metadata().file_metadata().schema()
    }

    /// An error about this file.
    pub fn error(&self, msg: impl Into<String>) -> Error {
        Error::Dataset {
            msg: msg.into(),
            path: self.path.clone(),
        }
    }

    /// Calls `each` on every row (columns `columns` only) of the row groups whose `index`
    /// column may hold a value in `index_range` (all row groups when `None` or when the file
    /// has no statistics). `each` returns `false` to stop early.
    pub fn for_each_row(
        &self,
        columns: &[&str],
        index_range: Option<Range<u64>>,
        each: impl FnMut(&Row) -> Result<bool>,
    ) -> Result<()> {
        self.for_each_row_where(columns, index_range.map(|r| ("index", r)), each)
    }

    /// [`Table::for_each_row`] with the row groups chosen by the statistics of any integer
    /// column: those whose `filter.0` column may hold a value in `filter.1`.
    pub fn for_each_row_where(
        &self,
        columns: &[&str],
        filter: Option<(&str, Range<u64>)>,
        mut each: impl FnMut(&Row) -> Result<bool>,
    ) -> Result<()> {
        let root = self.root();
        let mut fields = Vec::new();
        for c in columns {
            let f = root
                .get_fields()
                .iter()
                .find(|f| f.name() == *c)
                .ok_or_else(|| {
                    self.error(format!(
                        "no column `{c}` (columns: {})",
                        self.columns().join(", ")
                    ))
                })?;
            fields.push(Arc::clone(f));
        }
        let projection = Type::group_type_builder(root.name())
            .with_fields(fields)
            .build()
            .map_err(|e| self.error(format!("cannot project columns ({e})")))?;
        let filter_leaf = filter.as_ref().and_then(|(name, _)| {
            self.reader
                .metadata()
                .file_metadata()
                .schema_descr()
                .columns()
                .iter()
                .position(|c| c.path().string() == *name)
        });
        for g in 0..self.reader.num_row_groups() {
            if let (Some((_, range)), Some(leaf)) = (&filter, filter_leaf)
                && !self.group_may_hold(g, leaf, range)
            {
                continue;
            }
            let group = self
                .reader
                .get_row_group(g)
                .map_err(|e| self.error(format!("row group {g}: {e}")))?;
            let rows = group
                .get_row_iter(Some(projection.clone()))
                .map_err(|e| self.error(format!("row group {g}: {e}")))?;
            for row in rows {
                let row = row.map_err(|e| self.error(format!("row group {g}: {e}")))?;
                if !each(&row)? {
                    return Ok(());
                }
            }
        }
        Ok(())
    }

    fn group_may_hold(&self, g: usize, leaf: usize, range: &Range<u64>) -> bool {
        let meta = self.reader.metadata().row_group(g).column(leaf);
        let Some(Statistics::Int64(s)) = meta.statistics() else {
            return true;
        };
        match (s.min_opt(), s.max_opt()) {
            (Some(&lo), Some(&hi)) => {
                hi >= 0 && (lo.max(0) as u64) < range.end && (hi as u64) >= range.start
            }
            _ => true,
        }
    }
}

/// The field `name` of `row`.
pub fn get<'a>(row: &'a Row, name: &str) -> Option<&'a Field> {
    row.get_column_iter()
        .find(|(n, _)| n.as_str() == name)
        .map(|(_, f)| f)
}

/// An integer field.
pub fn as_i64(f: &Field) -> Option<i64> {
    Some(match *f {
        Field::Byte(x) => x.into(),
        Field::Short(x) => x.into(),
        Field::Int(x) => x.into(),
        Field::Long(x) => x,
        Field::UByte(x) => x.into(),
        Field::UShort(x) => x.into(),
        Field::UInt(x) => x.into(),
        Field::ULong(x) => i64::try_from(x).ok()?,
        _ => return None,
    })
}

/// A number field (integers widen).
pub fn as_f64(f: &Field) -> Option<f64> {
    match *f {
        Field::Float(x) => Some(x.into()),
        Field::Double(x) => Some(x),
        Field::Float16(x) => Some(x.to_f64()),
        _ => as_i64(f).map(|x| x as f64),
    }
}

/// All numbers of a (possibly nested) list field, in row-major order; `None` when it holds
/// anything else (a null included).
pub fn flatten_f64(f: &Field, out: &mut Vec<f64>) -> Option<()> {
    match f {
        Field::ListInternal(list) => {
            for e in list.elements() {
                flatten_f64(e, out)?;
            }
            Some(())
        }
        other => {
            out.push(as_f64(other)?);
            Some(())
        }
    }
}

/// A string field.
pub fn as_str(f: &Field) -> Option<&str> {
    match f {
        Field::Str(s) => Some(s),
        _ => None,
    }
}

/// The bytes of an image field (`struct<bytes: binary, path: string>`, or plain binary).
pub fn image_bytes(f: &Field) -> Option<&[u8]> {
    match f {
        Field::Bytes(b) => Some(b.data()),
        Field::Group(row) => match get(row, "bytes")? {
            Field::Bytes(b) => Some(b.data()),
            _ => None,
        },
        _ => None,
    }
}

/// A short description of a field's kind, for messages.
pub fn kind(f: &Field) -> String {
    match f {
        Field::Null => "null".into(),
        Field::ListInternal(l) => format!("a list of {}", l.len()),
        Field::Group(_) => "a struct".into(),
        Field::Str(_) => "a string".into(),
        Field::Bytes(_) => "bytes".into(),
        other => format!("{other}"),
    }
}
