//! Writing one shard from its frames' records, in manifest order ([`ShardWriter`]).
//!
//! Two strategies, same bytes:
//! - **streamed**: when the shard stores its views first ([`schema::views_first`]), the header
//!   is written up front assuming every frame of the shard succeeds, and each frame's views go
//!   to disk as soon as the frame arrives; the masks, source images and small tensors follow at
//!   the end of the shard ([`ShardWriter::finish`] → `finish_streamed`).
//! - **from memory**: when a frame of the shard fails, the header written up front is wrong (it
//!   counted that frame). The views already streamed are read back — frame j's view v sits at
//!   data offset `(j·K + v)·H·W·3`, because `views` is the first tensor and frames were streamed
//!   in order with K views each — and the whole shard is written again from memory with the
//!   right header (`rewrite_from_memory`). Shards that do not store views first are always
//!   written this way.

use super::plan::Plan;
use super::render::FrameOutcome;
use crate::bank::FailedFrame;
use crate::bank::shard::{PendingShard, ShardStream, TensorData, write_shard_unsynced};
use crate::error::{Error, Result};
use crate::input::Frame;
use crate::perturb::PerturbPer;
use crate::schema::{self, FrameRecord, meta, tensor};
use std::borrow::Cow;
use std::collections::BTreeMap;

/// What the writer reports of one shard.
pub(crate) struct ShardWritten {
    /// The shard's file name.
    pub file: String,
    /// BLAKE3 of the file, hex.
    pub blake3: String,
    /// Frames written into it.
    pub frames: usize,
    /// Views written into it.
    pub views: u64,
    /// File size, bytes.
    pub bytes: u64,
    /// Frames of the shard recorded as failed.
    pub failures: Vec<FailedFrame>,
}

/// One shard being written.
pub(crate) struct ShardWriter<'p> {
    plan: &'p Plan<'p>,
    shard: usize,
    name: String,
    /// The shard's manifest frames (all of them, failed ones included).
    frames: &'p [Frame],
    /// The file, when the views are streamed (header assumes every frame succeeds).
    stream: Option<ShardStream>,
    /// Frames whose views are already in `stream` (the first ones, up to the first failure).
    streamed: usize,
    records: Vec<FrameRecord>,
    failures: Vec<FailedFrame>,
    /// BLAKE3 of the shard's inputs (metadata `inputs_blake3`).
    inputs: String,
}

impl<'p> ShardWriter<'p> {
    /// Starts shard `s`: with views-first shards, creates its temporary file and writes the
    /// header for the case that every frame succeeds.
    pub fn begin(plan: &'p Plan<'p>, s: usize) -> Result<ShardWriter<'p>> {
        let frames = plan.shard_frames(s);
        let name = schema::shard_file_name(s);
        let dims = plan.shard_dims(frames.len());
        let inputs = plan.shard_inputs(s)?;
        // A frame that will fail for its metadata would make the up-front header wrong.
        let any_oversize = frames
            .iter()
            .any(|f| plan.header.oversize.contains(&f.index));
        let stream = if schema::views_first(&dims) && !any_oversize {
            let specs = schema::shard_tensors(&dims);
            if specs.first().map(|t| t.name) != Some(tensor::VIEWS) {
                return Err(Error::Internal(format!(
                    "{name}: views-first shard does not start with `views`"
                )));
            }
            let all: Vec<&Frame> = frames.iter().collect();
            let metadata = shard_metadata(plan, s, &inputs, &all, &[]);
            Some(ShardStream::create(plan.out(), &name, &metadata, &specs)?)
        } else {
            None
        };
        Ok(ShardWriter {
            plan,
            shard: s,
            name,
            frames,
            stream,
            streamed: 0,
            records: Vec::with_capacity(frames.len()),
            failures: Vec::new(),
            inputs,
        })
    }

    /// Frames the shard expects (written or failed).
    pub fn expected_frames(&self) -> usize {
        self.frames.len()
    }

    /// Takes the next frame's outcome (in manifest order). While no frame has failed, a
    /// streamed shard's views go to disk now and their buffers back to the pool.
    pub fn push(&mut self, outcome: FrameOutcome) -> Result<()> {
        match outcome {
            FrameOutcome::Written(mut record) => {
                if let (Some(st), true) = (self.stream.as_mut(), self.failures.is_empty()) {
                    for view in std::mem::take(&mut record.views) {
                        st.write(&view)?;
                        self.plan.buffers.recycle(view);
                    }
                    self.streamed += 1;
                }
                self.records.push(*record);
            }
            FrameOutcome::Failed(f) => self.failures.push(f),
        }
        Ok(())
    }

    /// Completes the shard (not yet durable nor renamed: the syncer commits it).
    pub fn finish(self) -> Result<(PendingShard, ShardWritten)> {
        let name = self.name.clone();
        let frames = self.records.len();
        let views = (frames * self.plan.config.views as usize) as u64;
        let (pending, failures) = match self.stream {
            Some(_) if self.failures.is_empty() => (self.finish_streamed()?, Vec::new()),
            _ => self.rewrite_from_memory()?,
        };
        let info = ShardWritten {
            file: name,
            blake3: pending.written.blake3.clone(),
            frames,
            views,
            bytes: pending.written.bytes,
            failures,
        };
        Ok((pending, info))
    }

    /// Every frame succeeded: the views are on disk; append the other tensors in file order.
    fn finish_streamed(mut self) -> Result<PendingShard> {
        let Some(mut st) = self.stream.take() else {
            return Err(Error::Internal(format!("{}: no stream", self.name)));
        };
        let dims = self.plan.shard_dims(self.records.len());
        for spec in schema::shard_tensors(&dims)
            .into_iter()
            .filter(|t| t.name != tensor::VIEWS)
        {
            for c in encode(&self.name, spec.name, &mut self.records)? {
                st.write(&c)?;
                // (source images are not recycled: each frame makes a new one)
                if let (Cow::Owned(b), tensor::MASKS) = (c, spec.name) {
                    self.plan.buffers.recycle(b);
                }
            }
        }
        st.finish()
    }

    /// A frame failed (or the shard is not views-first): get the streamed views back and write
    /// the shard again from memory, with the header of the frames actually written.
    fn rewrite_from_memory(mut self) -> Result<(PendingShard, Vec<FailedFrame>)> {
        let k = self.plan.config.views as usize;
        let view_bytes = 3 * self.plan.out_w as usize * self.plan.out_h as usize;
        if let Some(st) = self.stream.as_mut() {
            // The streamed views come back into memory: check that they fit first (an error
            // then drops the stream, which removes its temporary file).
            let back = (self.streamed as u64)
                .saturating_mul(k as u64)
                .saturating_mul(view_bytes as u64);
            let mut probe: Vec<u8> = Vec::new();
            probe
                .try_reserve_exact(usize::try_from(back).unwrap_or(usize::MAX))
                .map_err(|_| Error::OutOfMemory {
                    what: format!(
                        "{}: reading back the {} streamed frames' views to rewrite the shard",
                        self.name, self.streamed
                    ),
                    bytes: back,
                })?;
            drop(probe);
            for (j, record) in self.records.iter_mut().take(self.streamed).enumerate() {
                for view in 0..k {
                    let offset = ((j * k + view) * view_bytes) as u64;
                    record.views.push(st.read_back(offset, view_bytes)?);
                }
            }
        }
        // Dropping the stream removes its temporary file.
        self.stream = None;
        let written: Vec<&Frame> = self
            .records
            .iter()
            .map(|r| self.plan.frame(r.frame_index))
            .collect();
        let metadata = shard_metadata(
            self.plan,
            self.shard,
            &self.inputs,
            &written,
            &self.failures,
        );
        let mut tensors = Vec::new();
        for spec in schema::shard_tensors(&self.plan.shard_dims(self.records.len())) {
            let chunks = encode(&self.name, spec.name, &mut self.records)?;
            tensors.push(TensorData { spec, chunks });
        }
        let pending = write_shard_unsynced(self.plan.out(), &self.name, &metadata, tensors)?;
        Ok((pending, self.failures))
    }
}

fn encode(shard: &str, name: &str, records: &mut [FrameRecord]) -> Result<schema::Chunks> {
    schema::encode_tensor(name, records)
        .ok_or_else(|| Error::Internal(format!("{shard}: no encoder for tensor `{name}`")))
}

/// The header metadata of shard `shard` holding `written` (in manifest order) and `failures`.
fn shard_metadata(
    plan: &Plan<'_>,
    shard: usize,
    inputs: &str,
    written: &[&Frame],
    failures: &[FailedFrame],
) -> BTreeMap<String, String> {
    let ds = &plan.dataset;
    let json = |v: serde_json::Value| v.to_string();
    let mut metadata = BTreeMap::new();
    let mut put = |k: &str, v: String| {
        metadata.insert(k.to_string(), v);
    };
    put(meta::FORMAT, schema::FORMAT.to_string());
    put(meta::CONFIG, plan.config.canonical_json());
    put(meta::SHARD, shard.to_string());
    put(
        meta::FIRST_FRAME_INDEX,
        plan.layout.frames(shard).start.to_string(),
    );
    put(meta::MANIFEST_FRAMES, ds.total_frames.to_string());
    put(meta::INPUTS_BLAKE3, inputs.to_string());
    put(
        meta::FRAME_IDS,
        json(serde_json::json!(
            written.iter().map(|f| f.id.clone()).collect::<Vec<_>>()
        )),
    );
    put(
        meta::FAILED,
        json(serde_json::to_value(failures).unwrap_or_default()),
    );
    // Per shard (not per manifest), so that a shard's bytes do not depend on which frames
    // the run loaded.
    if written.iter().any(|f| f.episode.is_some()) {
        let v: Vec<_> = written.iter().map(|f| f.episode.clone()).collect();
        put(meta::EPISODES, json(serde_json::json!(v)));
    }
    if written.iter().any(|f| f.instruction.is_some()) {
        let v: Vec<_> = written.iter().map(|f| f.instruction.clone()).collect();
        put(meta::INSTRUCTIONS, json(serde_json::json!(v)));
    }
    // Every episode with a frame in the shard's range (failed frames included), so that the
    // record does not depend on which frames failed.
    if plan.config.perturb_per == PerturbPer::Episode {
        let records = super::episodes::records_of(plan, &plan.layout.frames(shard));
        put(
            meta::EPISODE_VIEWS,
            json(serde_json::to_value(records).unwrap_or_default()),
        );
    }
    metadata
}
