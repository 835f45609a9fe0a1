//! viewbank-train: the OC-VLA++ training objectives over viewbank view banks.
//!
//! Architecture-agnostic: any policy that predicts diffusion noise ε or flow velocity U for an
//! action chunk can be trained with [`objectives`] (clean-action recovery, the cross-view action
//! equivariance loss) and [`actions`] (robot ↔ camera frame changes of chunks). A small
//! reference policy makes the whole loop run on CPU.
//!
//! # Conventions
//! The geometry conventions are the project's, in docs/FORMAT.md ("Conventions"):
//! - Camera frame: OpenCV (x right, y down, z forward). `a_from_b` maps frame-b coordinates into
//!   frame a; `cam_from_robot` maps robot-frame points into the camera.
//! - Quaternions are `xyzw` (scalar last) and unit.
//!
//! This crate adds its action layout: a chunk position is `[x, y, z, qx, qy, qz, qw, gripper]`
//! (metres, a unit quaternion, a scalar gripper command). The bank's `actions` are robot-frame;
//! [`actions`] moves chunks into a camera's frame and back, sign-canonicalizing the quaternion
//! to w ≥ 0 after every change (`q` and `−q` are the same rotation).

pub mod acos;
pub mod actions;
pub mod bank;
pub mod checkpoint;
pub mod config;
pub mod conv;
pub mod data;
pub mod error;
pub mod eval;
pub mod inference;
pub mod loader;
pub mod model;
pub mod names;
pub mod objectives;
pub mod optim;
pub mod pose;
pub mod recipe;
pub mod rng;
pub mod run;
pub mod sampler;
pub mod schedule;
#[cfg(test)]
pub(crate) mod testutil;
pub mod trainer;

pub use error::{Result, TrainError};
