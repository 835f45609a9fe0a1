//! viewbank: bounded-perturbation camera view banks for robot learning (OC-VLA++).
//!
//! For every calibrated RGB frame with metric geometry (a depth file, or later a monocular
//! model), viewbank samples bounded SE(3) perturbations `cam_k_from_cam`, z-buffer-reprojects the
//! frame's points into each perturbed camera, keeps views with enough coverage, and writes sharded
//! safetensors banks.
//!
//! # Conventions (fixed for the whole project)
//! - Camera frame: OpenCV — x right, y down, z forward; depth is z (not ray length).
//! - A transform `a_from_b` maps coordinates in frame b into frame a: `p_a = a_from_b · p_b`.
//!   `cam_from_robot` maps robot-frame points into the camera; `robot_from_cam` is its inverse
//!   (the camera pose in the robot frame). A view k has `cam_k_from_cam` (the sampled ΔT) and
//!   `cam_k_from_robot = cam_k_from_cam · cam_from_robot`.
//! - Pixel (col, row) has its centre at integer coordinates; `K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]`.
//! - Quaternions are `xyzw` (scalar last) and unit.

pub mod bank;
pub mod camera;
pub mod config;
pub mod digest;
pub mod error;
pub mod export;
pub mod fill;
pub mod fsio;
pub mod geometry;
pub mod imageio;
pub mod input;
pub mod inspect;
pub mod mesh;
pub mod moge;
pub mod npy;
pub mod perturb;
pub mod pipeline;
pub mod preview;
pub mod progress;
pub mod render;
pub mod replace;
pub mod schema;
pub mod splat;
pub mod transform;
pub mod verify;

pub use error::{Error, Result};
/// LeRobot input (kept at the crate root for existing callers).
pub use input::lerobot;

/// The tool version written into `index.json`.
pub const TOOL_VERSION: &str = env!("CARGO_PKG_VERSION");
