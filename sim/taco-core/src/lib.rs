//! taco-core: the one vocabulary every taco crate speaks (issue #12).
//!
//! Each name, unit, bound and layout that more than one crate needs is defined here once: the
//! simulator, the predictor loader, the search, the wire conversions, the server and the
//! clients import it. No I/O, no dependencies beyond `serde` and `thiserror`.
//!
//! ```text
//! airframe  an X quadrotor's physical parameters: order, names, units, admissible bounds
//! error     FieldError: a value that is wrong, with the path of its field
//! gains     the 8 controller gains: order, names, units, nominal values, the training box
//! measures  the 8 performance measures: order, names, units
//! layout    the predictor's input: observation, lookahead τ̄, horizon, both model layouts
//! query     a vehicle's question (VehicleQuery) and a search budget, in domain terms
//! ```
pub mod airframe;
pub mod error;
pub mod gains;
pub mod layout;
pub mod measures;
pub mod query;

pub use airframe::{AIRFRAME_DIM, AIRFRAME_NAMES, Airframe, AirframeBounds};
pub use error::FieldError;
pub use gains::{GAIN_NAMES, GainBounds, Gains, NUM_GAINS, TRAINING_GAIN_BOUNDS};
pub use layout::{LOOKAHEAD_DT_S, LOOKAHEAD_POINTS, Lookahead, ModelKind, OBS_DIM, Observation};
pub use measures::{MEASURE_NAMES, MEASURE_UNITS, NUM_MEASURES, cost};
pub use query::{Answer, BudgetRequest, SearchBudget, SearchMode, Selection, VehicleQuery};
