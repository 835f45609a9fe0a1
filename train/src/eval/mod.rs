//! Open-loop evaluation: sample a chunk for each frame's original view and each synthesized
//! view (DDIM with 10 steps, or 10 Euler steps of the flow), map it to the robot frame with Ψ,
//! and compare with the bank's robot-frame targets at every valid position: translation error
//! ‖p̂ − p‖ in cm, rotation error 2·acos(|⟨q̂, q⟩|) in degrees, gripper error |ĝ − g|. Delta
//! chunks are integrated from the state first, so errors are always of absolute poses.
//!
//! The final chunk position (the last valid one) is also scored on its own: its translation and
//! rotation errors, and *success* = its position within the success radius of the expert's final
//! target (the grasp point, in the fixtures' and the evidence benchmark's expert) and its gripper
//! command on the same side of 0.5 as the expert's.
//!
//! [`evaluate`] (`driver`) scores the frames as [`EvalOptions`] (`options`) say, with the
//! policy inputs and the Ψ-decode of one frame in `frame` and `--diagnose`'s [`Diagnosis`] in
//! `diagnose`; [`report`] holds what comes out and [`stats`] the error arithmetic. The chunks
//! are drawn by [`crate::inference::ChunkSampler`].

mod diagnose;
mod driver;
mod frame;
mod options;
pub mod report;
pub mod stats;

pub use driver::evaluate;
pub use options::{EvalOptions, EvalSplit, SUCCESS_RADIUS_CM, SamplingOverrides};
pub use report::{Diagnosis, ErrorStats, EvalReport, NoiseProbe};
pub use stats::{is_success, median, pearson, quantile};
