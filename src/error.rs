//! The crate's top-level error: one variant per module error.

/// Any error densa's library returns.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Synthetic scene generation.
    #[error(transparent)]
    Sim(#[from] crate::sim::SimError),
    /// Trajectory evaluation.
    #[error(transparent)]
    Eval(#[from] crate::eval::EvalError),
    /// Reading datasets, images, calibration or point clouds.
    #[error(transparent)]
    Dataset(#[from] crate::io::DatasetError),
    /// Reading or writing a trajectory file.
    #[error(transparent)]
    Trajectory(#[from] crate::trajectory::TrajectoryError),
}
