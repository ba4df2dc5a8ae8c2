//! The model side: what a bundle is and how a frame becomes the policy's
//! outputs.
//!
//! In the order a frame meets them: [`contract`] (the fixed sizes, commands
//! and part I/O shared with the exporter: pure data), [`manifest`]
//! (`manifest.json` parsed and validated: pure), [`bundle`] (files read,
//! hashed, their ONNX I/O checked, tract plans made: start-up only),
//! [`preprocess`] (camera frame → model input, allocation-free per frame),
//! [`policy`] (the [`policy::Policy`] trait and its data types) and
//! [`tract_policy`] (the tract backend); beside them, statedrive's own
//! kernels ([`kernels`]: softmax rows, ELU; [`conv`]: the backbone's
//! convolutions) and the tract ops that run them ([`fast_ops`]).
//!
//! This layer imports nothing else of the crate: the control core and the
//! loop build on it, never the other way round. `bundle` and `tract_policy`
//! need the `tract` feature. Nothing here reads a clock for a decision, does
//! I/O after start-up or panics on bad input.

#[cfg(feature = "tract")]
pub mod bundle;
pub mod contract;
pub mod conv;
#[cfg(feature = "tract")]
pub mod fast_ops;
pub mod kernels;
pub mod manifest;
pub mod policy;
pub mod preprocess;
#[cfg(feature = "tract")]
pub mod tract_policy;
