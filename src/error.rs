//! The crate's top-level error: one variant per module error.

/// Any error densa's library returns.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Dense bundle adjustment.
    #[error(transparent)]
    Ba(#[from] crate::ba::BaError),
    /// Correlation volumes.
    #[error(transparent)]
    Corr(#[from] crate::corr::CorrError),
    /// Configuration loading and validation.
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    /// The weight-free descriptor.
    #[error(transparent)]
    Features(#[from] crate::features::FeatureError),
    /// The frame graph.
    #[error(transparent)]
    Graph(#[from] crate::graph::GraphError),
    /// The SLAM system.
    #[error(transparent)]
    Slam(#[from] crate::slam::SlamError),
    /// An update operator.
    #[error(transparent)]
    Update(#[from] crate::update::UpdateError),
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
    /// Networks (ONNX Runtime, model manifests).
    #[error(transparent)]
    Net(#[from] crate::net::NetError),
}
