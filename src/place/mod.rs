//! Place recognition: a bag-of-words vocabulary over ORB descriptors ([`vocab`]), trained by
//! densa itself ([`train`]), and a keyframe database with loop-candidate selection and the
//! consistency test ([`database`]). Every pipeline uses it: the sparse one for loop closure
//! and relocalisation, the dense one for loop edges of its global BA.
//!
//! # References
//! - D. Gálvez-López, J. D. Tardós, "Bags of binary words for fast place recognition in image
//!   sequences", IEEE T-RO 2012 (DBoW2: vocabulary tree, TF-IDF, L1 score, direct index).
//! - R. Mur-Artal, J. M. M. Montiel, J. D. Tardós, "ORB-SLAM", IEEE T-RO 2015, §VII-A (loop
//!   candidates, covisibility groups, consistency) and §V-C (relocalisation candidates).

pub mod database;
pub mod eval;
pub mod train;
pub mod vocab;

pub use database::{CandidateParams, Consistency, EntryId, PlaceDatabase, PlaceMatch};
pub use vocab::{BowVector, FeatureVector, VocabError, VocabParams, Vocabulary, WordId};
