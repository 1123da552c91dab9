//! Physics, the layer above [`crate::geometry`]: what each sensor reads for a
//! given magnet pose.
//!
//! * [`fields`]: the point dipole, the magnet bodies and the [`fields::Source`]
//!   trait the pose solver is generic over;
//! * [`exact`]: the exact cylinder/ring/sphere kernels and the dipole +
//!   octupole model;
//! * [`terms`]: the effects catalogue, one parameter struct per term, each
//!   validating and installing itself through [`terms::Term`];
//! * [`model`]: the composed [`model::ForwardModel`] built from a JSON
//!   [`model::ModelSpec`] and evaluated term by term in a fixed order;
//! * [`jacobian`]: the analytic pose Jacobian of that model, the source's
//!   pushed through every term.
//!
//! Nothing here knows of the solvers of the layer above, or of Python.

pub mod exact;
pub mod fields;
pub mod jacobian;
pub mod model;
pub mod terms;

pub use model::{ForwardModel, ModelSpec, SourceSpec};
pub use terms::{Effect, FaultKind, Term};
