//! The three DROID-SLAM networks of one weights folder, opened and checked together.
//!
//! A weights folder holds `manifest.toml` with entries `droid_fnet`, `droid_cnet` and
//! `droid_update` and their ONNX files (`tools/droid_export/droid_export.py` writes all
//! four). Opening checks each model against its entry ([`super::session`]) and the
//! dimensions between them: cnet's `Hd`/`Ci` must equal the update's inputs.

use super::NetError;
use super::cnet::ContextNet;
use super::fnet::FeatureNet;
use super::manifest::Manifest;
use super::session::SessionOptions;
use super::update::UpdateNet;
use std::path::Path;

/// fnet, cnet and the update operator.
#[derive(Debug)]
pub struct DroidNetworks {
    /// Feature encoder.
    pub fnet: FeatureNet,
    /// Context encoder.
    pub cnet: ContextNet,
    /// Update operator.
    pub update: UpdateNet,
}

impl DroidNetworks {
    /// Opens the three models of the weights folder (or manifest file) `dir`.
    pub fn open(dir: &Path, options: &SessionOptions) -> Result<Self, NetError> {
        let manifest = Manifest::load(dir)?;
        let fnet = FeatureNet::open(&manifest, options)?;
        let cnet = ContextNet::open(&manifest, options)?;
        let update = UpdateNet::open(&manifest, options)?;
        let mismatch = |what: &str, a: usize, b: usize| NetError::Manifest {
            path: manifest.path.clone(),
            message: format!("droid_cnet gives {what} = {a} but droid_update expects {b}"),
        };
        if cnet.hidden_dim() != update.hidden_dim() {
            return Err(mismatch("Hd", cnet.hidden_dim(), update.hidden_dim()));
        }
        if cnet.context_dim() != update.context_dim() {
            return Err(mismatch("Ci", cnet.context_dim(), update.context_dim()));
        }
        Ok(Self { fnet, cnet, update })
    }
}
