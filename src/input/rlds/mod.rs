//! RLDS datasets (TFDS TFRecord shards): the readers of the TFRecord framing, `tf.train.Example`
//! and `features.json`.

pub mod example;
pub mod features;
pub mod tfrecord;
