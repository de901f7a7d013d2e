//! What the commands share: arguments and defaults, failures and their exit status, reading
//! grids and models, images, the guard against overwriting inputs, progress, plots and the
//! comparison and trade-off reports. Command files import this module and the libraries, never
//! each other.

pub mod args;
pub mod describe;
pub mod failure;
pub mod far_view;
pub mod images;
pub mod load;
pub mod paths;
pub mod plots;
pub mod progress;
pub mod reports;
