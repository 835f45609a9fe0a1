//! The per-frame source record a bank stores: joins a bank frame back to the dataset row it
//! came from (the `lerobot_*` tensors).

/// The LeRobot row a frame came from: joins a bank frame back to its dataset row.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LeRobotRow {
    /// The row's global `index`.
    pub index: i64,
    /// `episode_index`.
    pub episode_index: i64,
    /// `frame_index`: the row's position within its episode.
    pub frame_index: i64,
    /// `timestamp`: seconds since the episode's start.
    pub timestamp: f32,
    /// `task_index`.
    pub task_index: i64,
}
