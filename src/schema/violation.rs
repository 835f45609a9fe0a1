//! How a shard's tensors can depart from the schema (a leaf: the error type carries it).

use super::DType;

/// A way a shard's tensors depart from the schema.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum SchemaViolation {
    /// A tensor the schema requires is absent.
    #[error("missing tensor `{tensor}`")]
    Missing { tensor: &'static str },
    /// A tensor has another dtype or shape than the schema's.
    #[error("tensor `{tensor}` is {} {actual_shape:?}, expected {} {expected_shape:?}", actual_dtype.name(), expected_dtype.name())]
    Mismatch {
        tensor: &'static str,
        expected_dtype: DType,
        expected_shape: Vec<usize>,
        actual_dtype: DType,
        actual_shape: Vec<usize>,
    },
    /// A tensor the schema does not know.
    #[error("unexpected tensor `{tensor}`")]
    Unexpected { tensor: String },
}
