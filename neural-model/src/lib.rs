//! Neural representations of heterogeneous translucent voxel media, after Gillooly et al.,
//! *Towards Neural Representations of Heterogeneous Translucent Voxelised Media* (CVMP 2023).
//!
//! - [`dataset`]: optically equivalent and general volumes in the unit cube, queries (illumination
//!   angles and entry points) and exact labels from `ground-truth`;
//! - [`model`] (candle), [`conv`] (kernel-2/stride-2 conv as a matmul) and [`lattice`] (exact
//!   chords through a reference lattice, the least-squares coarsening, the eigensolver);
//! - [`train`], [`eval`] (beside the non-learned linear code, the block mean, two linear
//!   references and the paper) and
//!   [`estimator`] (batched queries; a whole grid behind `ThroughputEstimator`);
//! - [`analysis`]: z_τ of optically equivalent structures, t-SNE and k-NN accuracy by angle;
//! - [`lod`]: the learned level of detail (a latent per cell, decoded into its shadow maps for
//!   a direction) and its training.
//!
//! It leans on `ground-truth` for labels, baselines and the ray/throughput types, so every method
//! answers through the same interface.

#![deny(missing_docs)]
#![forbid(unsafe_code)]

pub mod analysis;
pub mod brick;
pub mod conv;
pub mod dataset;
pub mod estimator;
pub mod eval;
pub mod lattice;
pub mod lod;
pub mod model;
pub mod train;
