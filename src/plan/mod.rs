//! Plans: CoT parsing into typed trajectories, the ego state they start from and their kinematic
//! check, and the paper's trajectory tools (modulation, open-loop evaluation, plots).

pub mod camera;
pub mod cot;
pub mod ego;
pub mod eval;
pub mod feasibility;
pub mod geometry;
pub mod intent;
pub mod kinematics;
pub mod modulate;
pub mod occupancy;
pub mod plot;
pub mod remote;
pub mod timing;
pub mod types;
pub mod waypoint_list;

pub use cot::{render_canonical, PlanParser, PlanParserError};
pub use types::{Emotion, Frame, Plan, Waypoint};
