//! viewbank-train: the OC-VLA++ training objectives over viewbank view banks.
//!
//! Architecture-agnostic: any policy that predicts diffusion noise ε or flow velocity U for an
//! action chunk can be trained with [`objectives`] (clean-action recovery, the cross-view action
//! equivariance loss) and [`actions`] (robot ↔ camera frame changes of chunks). A small
//! reference policy makes the whole loop run on CPU.
//!
//! # Conventions (the project's, see viewbank's docs)
//! - Camera frame: OpenCV (x right, y down, z forward). `a_from_b` maps frame-b coordinates into
//!   frame a; `cam_from_robot` maps robot-frame points into the camera.
//! - An action position is `[x, y, z, qx, qy, qz, qw, gripper]`: metres, unit quaternion `xyzw`
//!   (scalar last, sign-canonicalized to w ≥ 0), gripper scalar.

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
