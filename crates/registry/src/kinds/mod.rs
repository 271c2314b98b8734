//! The registered kinds: each maps the request's proto hyperparameters onto its crate's config and
//! delegates training and loading to that crate.

mod cdsb;
mod fqe;
mod gaussian;

pub(crate) use cdsb::CdsbKind;
pub(crate) use fqe::FqeKind;
pub(crate) use gaussian::GaussianKind;

/// The error for hyperparameters of another kind.
fn foreign(kind: &str) -> String {
    format!("hyperparameters: the hyperparameters given do not belong to model kind {kind}")
}
