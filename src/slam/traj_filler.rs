//! A pose for every input frame (DROID-SLAM's trajectory filler, `trajectory_filler.py`, which
//! re-tracks every frame against the final map with motion-only BA).
//!
//! Each processed frame keeps a record: its stamp, its reference keyframe `r` and its pose
//! relative to it, so its pose follows the keyframe's refined one,
//! `cam_from_world = cam_from_ref · ref_from_world` ([`TrajFiller::trajectory`]). A keyframe
//! is its own reference. With `system.refill` (default) a non-keyframe's `cam_from_ref` is
//! tracked once more when the map around its reference is refined: the frames after keyframe
//! `k − 1` are re-tracked when keyframe `k`'s frontend has run, the newest at the end after the
//! backend ([`TrajFiller::refill`]). Until then the frames wait with their data, at most
//! `system.refill_max_pending` of them (older ones keep their tracked pose). A frame whose
//! re-tracking fails or is not confident keeps its tracked pose; one whose reference was
//! frozen out of the buffer meanwhile is not re-tracked.

use super::SlamError;
use super::frontend::Removal;
use super::rounds::Rounds;
use super::setup::Setup;
use super::tracker::Tracker;
use super::video::{FrameData, KeyframeBuffer};
use crate::Trajectory;
use crate::geometry::Se3;
use std::collections::VecDeque;

/// One processed frame.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct FrameRecord {
    pub tstamp_secs: f64,
    pub reference: usize,
    pub cam_from_ref: Se3,
    pub lost: bool,
}

/// The trajectory-filler stage: every frame's record, and the frames waiting to be re-tracked.
#[derive(Default)]
pub(crate) struct TrajFiller {
    records: Vec<FrameRecord>,
    /// Non-keyframes waiting to be re-tracked: (record index, their data).
    pending: VecDeque<(usize, FrameData)>,
}

impl TrajFiller {
    /// Frames recorded so far.
    pub fn len(&self) -> usize {
        self.records.len()
    }

    /// The newest record.
    pub fn last(&self) -> Option<&FrameRecord> {
        self.records.last()
    }

    /// Records a processed frame.
    pub fn push(&mut self, record: FrameRecord) {
        self.records.push(record);
    }

    /// Queues the newest record's frame for the refill, dropping the oldest waiting one when
    /// `system.refill_max_pending` wait already.
    pub fn queue_last(&mut self, setup: &Setup, data: FrameData) {
        if self.pending.len() >= setup.tuning.refill_max_pending {
            self.pending.pop_front();
        }
        self.pending.push_back((self.records.len() - 1, data));
    }

    /// Follows a removed keyframe ([`Removal`]): the frames tracked against it, its own among
    /// them, are re-referenced to its predecessor at the poses they have now
    /// (`cam_from_a = cam_from_r · r_from_a`), later references shift down by one, and its own
    /// frame joins those waiting for the refill.
    pub fn keyframe_removed(&mut self, setup: &Setup, removal: Removal) {
        let Removal {
            removed: r,
            kept: a,
            r_from_a,
            data,
        } = removal;
        let own_record = self.records.iter().position(|rec| rec.reference == r);
        for rec in &mut self.records {
            if rec.reference == r {
                rec.reference = a;
                rec.cam_from_ref = rec.cam_from_ref * r_from_a;
            } else if rec.reference > r {
                rec.reference -= 1;
            }
        }
        if let Some(idx) = own_record
            && setup.refills()
            && self.pending.len() < setup.tuning.refill_max_pending
            && !self.records[idx].lost
        {
            self.pending.push_front((idx, data));
        }
    }

    /// Re-tracks the waiting frames against their reference keyframes as they are now (see
    /// the module docs).
    pub fn refill(
        &mut self,
        setup: &Setup,
        tracker: &mut Tracker,
        rounds: &mut Rounds,
        video: &KeyframeBuffer,
    ) -> Result<(), SlamError> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let pending = std::mem::take(&mut self.pending);
        let cold = self.records.len() <= 1;
        let mut updated = 0usize;
        for (idx, data) in &pending {
            let rec = &self.records[*idx];
            let r = rec.reference;
            if video[r].frozen {
                continue;
            }
            let kf_pose = video[r].cam_from_world;
            let start = rec.cam_from_ref * kf_pose;
            let (pose, _, tracked, ok) =
                tracker.track_against(setup, rounds, video, r, data, start, cold)?;
            if ok && tracked >= setup.tuning.min_tracked_fraction {
                self.records[*idx].cam_from_ref = pose * kf_pose.inverse();
                updated += 1;
            }
        }
        tracing::debug!(frames = pending.len(), updated, "refill");
        Ok(())
    }

    /// Whether frames wait for the refill.
    pub fn has_pending(&self) -> bool {
        !self.pending.is_empty()
    }

    /// Bytes of the waiting frames and the records.
    pub fn memory_bytes(&self) -> usize {
        self.pending
            .iter()
            .map(|(_, d)| d.memory_bytes())
            .sum::<usize>()
            + self.records.len() * std::mem::size_of::<FrameRecord>()
    }

    /// `world_from_cam` of every frame with a stamp later than the one before it (a repeated
    /// stamp keeps its first frame), and the record indices of the frames marked lost.
    pub fn trajectory(&self, video: &KeyframeBuffer) -> (Trajectory, Vec<usize>) {
        let mut trajectory = Trajectory::new();
        let mut lost_frames = Vec::new();
        let mut last_stamp = f64::NEG_INFINITY;
        for (idx, rec) in self.records.iter().enumerate() {
            if rec.tstamp_secs <= last_stamp {
                continue;
            }
            last_stamp = rec.tstamp_secs;
            let cam_from_world = rec.cam_from_ref * video[rec.reference].cam_from_world;
            trajectory.push(rec.tstamp_secs, cam_from_world.inverse());
            if rec.lost {
                lost_frames.push(idx);
            }
        }
        (trajectory, lost_frames)
    }
}
