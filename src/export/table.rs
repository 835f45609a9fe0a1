//! Parquet tables the way lerobot (through pyarrow and Hugging Face `datasets`) writes them:
//! columns of a few shapes turned into Arrow arrays, written with Snappy compression, with the
//! schema metadata `datasets` and pandas read back (`huggingface`, `pandas`).

use crate::error::{Error, Result};
use arrow_array::{
    ArrayRef, FixedSizeListArray, Float32Array, Float64Array, Int64Array, LargeStringArray,
    ListArray, RecordBatch, StringArray,
};
use arrow_buffer::OffsetBuffer;
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The name `datasets` gives list elements.
const ELEMENT: &str = "element";

/// One column's values.
#[derive(Clone, Debug)]
pub enum Col {
    /// int64 scalars.
    I64(Vec<i64>),
    /// float32 scalars.
    F32(Vec<f32>),
    /// float64 scalars.
    F64(Vec<f64>),
    /// A float32 vector of `n` per row (`fixed_size_list<float>[n]`, HF `List(length=n)`).
    FixedF32 { n: usize, values: Vec<f32> },
    /// A float32 `rows × cols` matrix per row, row-major (HF `Array2D`: a list of lists
    /// tagged with the extension type).
    Array2dF32 {
        rows: usize,
        cols: usize,
        values: Vec<f32>,
    },
    /// A list of strings per row.
    ListStr(Vec<Vec<String>>),
    /// A list of float64 per row.
    ListF64(Vec<Vec<f64>>),
    /// A list of int64 per row.
    ListI64(Vec<Vec<i64>>),
    /// Per row a (C, 1, 1) float64 array (lerobot's per-channel image statistics).
    ChannelsF64(Vec<Vec<f64>>),
    /// large_string scalars (pandas' string index).
    LargeStr(Vec<String>),
}

fn list_field(inner: DataType) -> Arc<Field> {
    Arc::new(Field::new(ELEMENT, inner, true))
}

fn list_of(
    inner: DataType,
    lengths: impl Iterator<Item = usize>,
    values: ArrayRef,
) -> Result<ArrayRef> {
    let field = list_field(inner);
    ListArray::try_new(field, OffsetBuffer::from_lengths(lengths), values, None)
        .map(|a| Arc::new(a) as ArrayRef)
        .map_err(|e| Error::Internal(format!("building a list column: {e}")))
}

impl Col {
    /// Rows in the column.
    pub fn len(&self) -> usize {
        match self {
            Col::I64(v) => v.len(),
            Col::F32(v) => v.len(),
            Col::F64(v) => v.len(),
            Col::FixedF32 { n, values } => values.len() / (*n).max(1),
            Col::Array2dF32 { rows, cols, values } => values.len() / (rows * cols).max(1),
            Col::ListStr(v) => v.len(),
            Col::ListF64(v) | Col::ChannelsF64(v) => v.len(),
            Col::ListI64(v) => v.len(),
            Col::LargeStr(v) => v.len(),
        }
    }

    /// Whether the column has no rows.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn to_arrow(&self) -> Result<(DataType, ArrayRef, HashMap<String, String>)> {
        let mut meta = HashMap::new();
        let arr: ArrayRef = match self {
            Col::I64(v) => Arc::new(Int64Array::from(v.clone())),
            Col::F32(v) => Arc::new(Float32Array::from(v.clone())),
            Col::F64(v) => Arc::new(Float64Array::from(v.clone())),
            Col::LargeStr(v) => Arc::new(LargeStringArray::from(v.clone())),
            Col::FixedF32 { n, values } => Arc::new(
                FixedSizeListArray::try_new(
                    list_field(DataType::Float32),
                    *n as i32,
                    Arc::new(Float32Array::from(values.clone())),
                    None,
                )
                .map_err(|e| Error::Internal(format!("building a vector column: {e}")))?,
            ),
            Col::Array2dF32 { rows, cols, values } => {
                let n = values.len() / (rows * cols).max(1);
                let inner = list_of(
                    DataType::Float32,
                    std::iter::repeat_n(*cols, n * rows),
                    Arc::new(Float32Array::from(values.clone())),
                )?;
                meta.insert(
                    "ARROW:extension:name".into(),
                    "datasets.features.features.Array2DExtensionType".into(),
                );
                meta.insert(
                    "ARROW:extension:metadata".into(),
                    format!("[[{rows}, {cols}], \"float32\"]"),
                );
                list_of(
                    inner.data_type().clone(),
                    std::iter::repeat_n(*rows, n),
                    inner,
                )?
            }
            Col::ListStr(v) => {
                let flat: Vec<&str> = v.iter().flatten().map(String::as_str).collect();
                list_of(
                    DataType::Utf8,
                    v.iter().map(Vec::len),
                    Arc::new(StringArray::from(flat)),
                )?
            }
            Col::ListF64(v) => list_of(
                DataType::Float64,
                v.iter().map(Vec::len),
                Arc::new(Float64Array::from(v.concat())),
            )?,
            Col::ListI64(v) => list_of(
                DataType::Int64,
                v.iter().map(Vec::len),
                Arc::new(Int64Array::from(v.concat())),
            )?,
            Col::ChannelsF64(v) => {
                let flat = v.concat();
                let n = flat.len();
                let l1 = list_of(
                    DataType::Float64,
                    std::iter::repeat_n(1, n),
                    Arc::new(Float64Array::from(flat)),
                )?;
                let l2 = list_of(l1.data_type().clone(), std::iter::repeat_n(1, n), l1)?;
                list_of(l2.data_type().clone(), v.iter().map(Vec::len), l2)?
            }
        };
        Ok((arr.data_type().clone(), arr, meta))
    }
}

/// Named columns of equal length.
#[derive(Clone, Debug, Default)]
pub struct Table {
    /// Column names, in order.
    pub names: Vec<String>,
    /// Their values.
    pub cols: Vec<Col>,
}

impl Table {
    /// Appends a column.
    pub fn push(&mut self, name: impl Into<String>, col: Col) {
        self.names.push(name.into());
        self.cols.push(col);
    }

    /// The table as one Arrow batch with `schema_meta` as the schema's metadata.
    pub fn batch(&self, schema_meta: &HashMap<String, String>) -> Result<RecordBatch> {
        let mut fields = Vec::with_capacity(self.cols.len());
        let mut arrays = Vec::with_capacity(self.cols.len());
        for (name, col) in self.names.iter().zip(&self.cols) {
            let (dt, arr, meta) = col.to_arrow()?;
            fields.push(Field::new(name, dt, true).with_metadata(meta));
            arrays.push(arr);
        }
        let schema = Arc::new(Schema::new_with_metadata(fields, schema_meta.clone()));
        RecordBatch::try_new(schema, arrays)
            .map_err(|e| Error::Internal(format!("building a parquet batch: {e}")))
    }
}

/// A parquet file being written, batch by batch (all batches of one schema).
pub struct ParquetOut {
    writer: Option<ArrowWriter<std::fs::File>>,
    path: PathBuf,
    schema_meta: HashMap<String, String>,
}

impl ParquetOut {
    /// A file at `path` (its schema is the first batch's).
    pub fn new(path: &Path, schema_meta: HashMap<String, String>) -> Self {
        ParquetOut {
            writer: None,
            path: path.to_path_buf(),
            schema_meta,
        }
    }

    /// Writes `table` as the next row group(s).
    pub fn write(&mut self, table: &Table) -> Result<()> {
        let batch = table.batch(&self.schema_meta)?;
        if self.writer.is_none() {
            if let Some(dir) = self.path.parent() {
                std::fs::create_dir_all(dir).map_err(|e| Error::io("creating", dir, e))?;
            }
            let file = std::fs::File::create(&self.path)
                .map_err(|e| Error::io("creating", &self.path, e))?;
            let props = WriterProperties::builder()
                .set_compression(Compression::SNAPPY)
                .build();
            let w =
                ArrowWriter::try_new(file, batch.schema(), Some(props)).map_err(|e| self.err(e))?;
            self.writer = Some(w);
        }
        if let Some(w) = self.writer.as_mut() {
            w.write(&batch).map_err(|e| Error::Export {
                msg: format!("writing {}: {e}", self.path.display()),
            })?;
        }
        Ok(())
    }

    /// Bytes written so far (flushed row groups plus the one in progress).
    pub fn bytes(&self) -> usize {
        self.writer
            .as_ref()
            .map_or(0, |w| w.bytes_written() + w.in_progress_size())
    }

    /// Whether nothing was written.
    pub fn is_empty(&self) -> bool {
        self.writer.is_none()
    }

    /// Finishes the file (its footer) and syncs it.
    pub fn close(mut self) -> Result<()> {
        if let Some(w) = self.writer.take() {
            let file = w.into_inner().map_err(|e| self.err(e))?;
            file.sync_all()
                .map_err(|e| Error::io("syncing", &self.path, e))?;
        }
        Ok(())
    }

    fn err(&self, e: parquet::errors::ParquetError) -> Error {
        Error::Export {
            msg: format!("writing {}: {e}", self.path.display()),
        }
    }
}

/// Writes `table` as a whole parquet file.
pub fn write_table(path: &Path, table: &Table, schema_meta: HashMap<String, String>) -> Result<()> {
    let mut out = ParquetOut::new(path, schema_meta);
    out.write(table)?;
    out.close()
}
