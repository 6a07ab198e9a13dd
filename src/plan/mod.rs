//! Plans: CoT parsing into typed trajectories, and the paper's trajectory tools (modulation,
//! open-loop evaluation, plots).

pub mod camera;
pub mod cot;
pub mod eval;
pub mod geometry;
pub mod modulate;
pub mod occupancy;
pub mod plot;
pub mod remote;
pub mod types;
pub mod waypoint_list;

pub use cot::{render_canonical, PlanParser, PlanParserError};
pub use types::{Emotion, Frame, Plan, Waypoint};
