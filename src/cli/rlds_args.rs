//! RLDS dataset flags of `generate` (docs/RLDS.md); the camera, calibration and chunk flags
//! are LeRobot's ([`super::lerobot_args`]).

use clap::Args;
use viewbank::input::rlds::RldsOptions;

/// How to read an RLDS dataset (a TFDS directory with dataset_info.json and features.json).
#[derive(Args, Debug, Clone)]
#[command(next_help_heading = "RLDS datasets")]
pub struct RldsArgs {
    /// The per-step action feature, chunked by --chunk (default: steps/action, when the
    /// dataset has it).
    #[arg(long, value_name = "FEATURE")]
    pub action_key: Option<String>,
    /// The per-step state feature, e.g. steps/observation/cartesian_position (default:
    /// steps/observation/state, when the dataset has it).
    #[arg(long, value_name = "FEATURE")]
    pub state_key: Option<String>,
}

impl RldsArgs {
    /// The library's options.
    pub fn options(&self) -> RldsOptions {
        RldsOptions {
            action_key: self.action_key.clone(),
            state_key: self.state_key.clone(),
            steps_table_dir: None,
        }
    }
}
