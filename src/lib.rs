//! # densa
//!
//! A dense, differentiable visual SLAM engine in the spirit of DROID-SLAM. Heavy math runs as
//! WGSL compute shaders through wgpu (any Vulkan / Metal / DX12 GPU, lavapipe in tests), with a
//! CPU backend that is both a production path and the test oracle. Networks run from ONNX files
//! through ONNX Runtime (`ort`, loaded dynamically).
//!
//! ## Conventions (stated once, used everywhere)
//! - Poses are named `a_from_b`: `cam_from_world` maps world points into the camera frame, and
//!   names compose right to left: `j_from_i = cam_from_world[j] * cam_from_world[i].inverse()`.
//! - Pose storage is `[tx, ty, tz, qx, qy, qz, qw]`; the SE3 tangent is `[τ; φ]` (translation
//!   part first); retractions act on the left: `T ← Exp(ξ) · T`.
//! - Inverse depth is called `disp`. Dense grids are at 1/8 of the input resolution, with the
//!   intrinsics scaled to match ([`geometry::Intrinsics::scaled`]).
//! - Pixel coordinates put the centre of the top-left pixel at (0, 0).
//! - Units go in names: `_secs`, `_m`, `_px`.

pub mod app;
pub mod ba;
pub mod config;
pub mod corr;
pub mod ekf;
pub mod error;
pub mod eval;
pub mod features;
pub mod fsutil;
pub mod geometry;
pub mod gpu;
pub mod graph;
pub mod io;
pub mod net;
pub mod place;
pub mod prior;
pub mod sim;
pub mod slam;
pub mod sparse;
pub mod trajectory;
pub mod update;

pub use error::Error;
pub use trajectory::Trajectory;
