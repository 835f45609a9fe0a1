//! Editing the LeRobot fixtures' parquet files in tests: a file is rewritten column by column
//! through the `parquet` crate's low-level API (every leaf column's values with its definition
//! and repetition levels, the schema and key-value metadata kept), so a test changes only the
//! values it names and the rest stays what lerobot wrote.

use parquet::column::reader::ColumnReader;
use parquet::column::writer::ColumnWriter;
use parquet::data_type::ByteArray;
use parquet::file::properties::WriterProperties;
use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::file::writer::SerializedFileWriter;
use std::path::Path;
use std::sync::Arc;

/// The values of one leaf column of one row group.
#[derive(Clone, Debug)]
pub enum Values {
    Bool(Vec<bool>),
    I32(Vec<i32>),
    I64(Vec<i64>),
    I96(Vec<parquet::data_type::Int96>),
    F32(Vec<f32>),
    F64(Vec<f64>),
    Bytes(Vec<ByteArray>),
    Fixed(Vec<parquet::data_type::FixedLenByteArray>),
}

/// One leaf column of one row group, as read.
#[derive(Clone, Debug)]
pub struct Column {
    /// Dotted path (`index`, `observation.images.side.bytes`, ...).
    pub path: String,
    pub values: Values,
    pub def: Vec<i16>,
    pub rep: Vec<i16>,
}

macro_rules! read_all {
    ($r:expr, $n:expr, $variant:ident) => {{
        let (mut def, mut rep, mut vals) = (Vec::new(), Vec::new(), Vec::new());
        let mut got = 0;
        while got < $n {
            let (records, _, _) = $r
                .read_records($n - got, Some(&mut def), Some(&mut rep), &mut vals)
                .unwrap();
            if records == 0 {
                break;
            }
            got += records;
        }
        (Values::$variant(vals), def, rep)
    }};
}

/// Rewrites the parquet file `path`, calling `edit(row_group, column)` on every leaf column of
/// every row group before writing it back.
pub fn rewrite(path: &Path, mut edit: impl FnMut(usize, &mut Column)) {
    let reader = SerializedFileReader::new(std::fs::File::open(path).unwrap()).unwrap();
    let meta = reader.metadata().clone();
    let schema = meta.file_metadata().schema_descr().root_schema_ptr();
    let mut groups = Vec::new();
    for g in 0..reader.num_row_groups() {
        let rg = reader.get_row_group(g).unwrap();
        let n = meta.row_group(g).num_rows() as usize;
        let mut cols = Vec::new();
        for c in 0..rg.num_columns() {
            let path = meta.row_group(g).column(c).column_path().string();
            let (values, def, rep) = match rg.get_column_reader(c).unwrap() {
                ColumnReader::BoolColumnReader(mut r) => read_all!(r, n, Bool),
                ColumnReader::Int32ColumnReader(mut r) => read_all!(r, n, I32),
                ColumnReader::Int64ColumnReader(mut r) => read_all!(r, n, I64),
                ColumnReader::Int96ColumnReader(mut r) => read_all!(r, n, I96),
                ColumnReader::FloatColumnReader(mut r) => read_all!(r, n, F32),
                ColumnReader::DoubleColumnReader(mut r) => read_all!(r, n, F64),
                ColumnReader::ByteArrayColumnReader(mut r) => read_all!(r, n, Bytes),
                ColumnReader::FixedLenByteArrayColumnReader(mut r) => read_all!(r, n, Fixed),
            };
            let mut col = Column {
                path,
                values,
                def,
                rep,
            };
            edit(g, &mut col);
            cols.push(col);
        }
        groups.push(cols);
    }
    drop(reader);
    let props = WriterProperties::builder()
        .set_key_value_metadata(meta.file_metadata().key_value_metadata().cloned())
        .build();
    let mut bytes = Vec::new();
    {
        let mut w = SerializedFileWriter::new(&mut bytes, schema, Arc::new(props)).unwrap();
        for cols in &groups {
            let mut rg = w.next_row_group().unwrap();
            let mut it = cols.iter();
            while let Some(mut cw) = rg.next_column().unwrap() {
                let col = it.next().unwrap();
                let def = (!col.def.is_empty()).then_some(&col.def[..]);
                let rep = (!col.rep.is_empty()).then_some(&col.rep[..]);
                match (cw.untyped(), &col.values) {
                    (ColumnWriter::BoolColumnWriter(t), Values::Bool(v)) => {
                        t.write_batch(v, def, rep).unwrap();
                    }
                    (ColumnWriter::Int32ColumnWriter(t), Values::I32(v)) => {
                        t.write_batch(v, def, rep).unwrap();
                    }
                    (ColumnWriter::Int64ColumnWriter(t), Values::I64(v)) => {
                        t.write_batch(v, def, rep).unwrap();
                    }
                    (ColumnWriter::Int96ColumnWriter(t), Values::I96(v)) => {
                        t.write_batch(v, def, rep).unwrap();
                    }
                    (ColumnWriter::FloatColumnWriter(t), Values::F32(v)) => {
                        t.write_batch(v, def, rep).unwrap();
                    }
                    (ColumnWriter::DoubleColumnWriter(t), Values::F64(v)) => {
                        t.write_batch(v, def, rep).unwrap();
                    }
                    (ColumnWriter::ByteArrayColumnWriter(t), Values::Bytes(v)) => {
                        t.write_batch(v, def, rep).unwrap();
                    }
                    (ColumnWriter::FixedLenByteArrayColumnWriter(t), Values::Fixed(v)) => {
                        t.write_batch(v, def, rep).unwrap();
                    }
                    _ => panic!("{}: column type changed", col.path),
                }
                cw.close().unwrap();
            }
            rg.close().unwrap();
        }
        w.close().unwrap();
    }
    std::fs::write(path, bytes).unwrap();
}

/// Sets the scalar int64 column `column` of the file's `row`-th row (counted across row
/// groups; the column must have no nulls) with `f`.
pub fn set_i64(path: &Path, column: &str, row: usize, f: impl Fn(i64) -> i64) {
    set_scalar(
        path,
        column,
        row,
        |v| match v {
            Values::I64(v) => v,
            other => panic!("{column} is not int64: {other:?}"),
        },
        f,
    );
}

/// [`set_i64`] for a double column.
pub fn set_f64(path: &Path, column: &str, row: usize, f: impl Fn(f64) -> f64) {
    set_scalar(
        path,
        column,
        row,
        |v| match v {
            Values::F64(v) => v,
            other => panic!("{column} is not double: {other:?}"),
        },
        f,
    );
}

/// [`set_i64`] for a float column.
pub fn set_f32(path: &Path, column: &str, row: usize, f: impl Fn(f32) -> f32) {
    set_scalar(
        path,
        column,
        row,
        |v| match v {
            Values::F32(v) => v,
            other => panic!("{column} is not float: {other:?}"),
        },
        f,
    );
}

/// [`set_i64`] for a byte-array column (an image column's `bytes` leaf).
pub fn set_bytes(path: &Path, column: &str, row: usize, bytes: Vec<u8>) {
    set_scalar(
        path,
        column,
        row,
        |v| match v {
            Values::Bytes(v) => v,
            other => panic!("{column} is not binary: {other:?}"),
        },
        |_| ByteArray::from(bytes.clone()),
    );
}

fn set_scalar<T>(
    path: &Path,
    column: &str,
    row: usize,
    pick: impl Fn(&mut Values) -> &mut Vec<T>,
    f: impl Fn(T) -> T,
) where
    T: Clone,
{
    let mut seen = 0;
    let mut done = false;
    rewrite(path, |_, col| {
        if col.path != column {
            return;
        }
        let v = pick(&mut col.values);
        if !done && row < seen + v.len() {
            let i = row - seen;
            v[i] = f(v[i].clone());
            done = true;
        }
        seen += v.len();
    });
    assert!(done, "{}: no row {row} in column {column}", path.display());
}

/// The values of a scalar int64 column, across row groups.
pub fn read_i64(path: &Path, column: &str) -> Vec<i64> {
    let reader = SerializedFileReader::new(std::fs::File::open(path).unwrap()).unwrap();
    let mut out = Vec::new();
    for row in reader.get_row_iter(None).unwrap() {
        let row = row.unwrap();
        for (name, field) in row.get_column_iter() {
            if name == column
                && let parquet::record::Field::Long(x) = field
            {
                out.push(*x);
            }
        }
    }
    out
}
