//! Progress reporting. The library never draws anything: it calls a [`Progress`] handle that
//! the binary provides (an indicatif bar on a terminal, plain lines otherwise, or nothing).

/// Receives progress events of a run. Implementations must be cheap and thread-safe.
pub trait Progress: Send + Sync {
    /// The run starts: `frames` to process (already-complete shards excluded).
    fn start(&self, _frames: u64) {}
    /// The geometry stage (decoding and depth or model inference) finished `frames` more frames.
    fn geometry_done(&self, _frames: u64) {}
    /// A frame is finished: `views` kept, or failed.
    fn frame_done(&self, _views: u64, _failed: bool) {}
    /// A shard file is complete (`kept` = found complete from an earlier run).
    fn shard_done(&self, _file: &str, _frames: usize, _kept: bool) {}
    /// A diagnostic line (e.g. a failed frame).
    fn note(&self, _msg: &str) {}
    /// The run is over.
    fn finish(&self) {}
}

/// A handle that reports nothing.
#[derive(Clone, Copy, Debug, Default)]
pub struct NoProgress;

impl Progress for NoProgress {}
