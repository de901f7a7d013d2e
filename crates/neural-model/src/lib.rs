//! Neural representations of heterogeneous translucent voxel media, after Gillooly et al.,
//! *Towards Neural Representations of Heterogeneous Translucent Voxelised Media* (CVMP 2023).
//!
//! So far this crate holds the [`dataset`]: optically equivalent and general volumes in the unit
//! cube, queries (illumination angles and entry points) and exact labels from `ground-truth`. It
//! depends on `ground-truth` only to label data; the candle model, its training and evaluation
//! follow in this crate.

pub mod conv;
pub mod dataset;
pub mod estimator;
pub mod eval;
pub mod lattice;
pub mod model;
pub mod train;
