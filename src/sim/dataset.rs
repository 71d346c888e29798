//! A [`SimScene`] as a [`Dataset`], so that `densa demo` and the tests run the same code path
//! as real sequences: left RGB, metric depth, the rectified right image and exact ground truth.

use super::{RenderOptions, SimScene};
use crate::Trajectory;
use crate::geometry::Intrinsics;
use crate::io::{Dataset, DatasetError, Frame, StereoRig};

/// A synthetic sequence served frame by frame (rendered on demand).
pub struct SimDataset {
    scene: SimScene,
    ground_truth: Trajectory,
    right: bool,
}

impl SimDataset {
    /// Wraps a scene; `right` renders the stereo image of every frame.
    pub fn new(scene: SimScene, right: bool) -> Self {
        let ground_truth = scene.ground_truth();
        Self {
            scene,
            ground_truth,
            right,
        }
    }

    /// The scene.
    pub fn scene(&self) -> &SimScene {
        &self.scene
    }
}

impl Dataset for SimDataset {
    fn name(&self) -> &str {
        "sim"
    }

    fn len(&self) -> usize {
        self.scene.len()
    }

    fn intrinsics(&self) -> Intrinsics {
        self.scene.intrinsics()
    }

    fn image_size(&self) -> (u32, u32) {
        (self.scene.config().width, self.scene.config().height)
    }

    fn stereo(&self) -> Option<StereoRig> {
        Some(StereoRig::rectified(self.scene.config().baseline_m))
    }

    fn has_depth(&self) -> bool {
        true
    }

    fn timestamp_secs(&self, i: usize) -> Result<f64, DatasetError> {
        if i < self.len() {
            Ok(self.scene.timestamp_secs(i))
        } else {
            Err(DatasetError::FrameIndex {
                dataset: "sim".into(),
                index: i,
                len: self.len(),
            })
        }
    }

    fn frame(&self, i: usize) -> Result<Frame, DatasetError> {
        let f = self
            .scene
            .render_with(i, RenderOptions { right: self.right })
            .map_err(|_| DatasetError::FrameIndex {
                dataset: "sim".into(),
                index: i,
                len: self.len(),
            })?;
        Ok(Frame {
            index: i,
            tstamp_secs: f.tstamp_secs,
            image: f.rgb,
            right: f.right_rgb,
            intrinsics: self.scene.intrinsics(),
            depth_m: Some(f.depth),
            depth_tstamp_secs: None,
            rolling_shutter: self.scene.row_timing(),
        })
    }

    fn ground_truth(&self) -> Option<&Trajectory> {
        Some(&self.ground_truth)
    }
}
