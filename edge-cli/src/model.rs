//! Opening a model file and binding the model from it, with errors that name the file.

use crate::error::{Error, Result};
use ivggt_core::model::StreamVggt;
use ivggt_quant::ModelFile;
use std::path::Path;

/// Opens a model file (safetensors or .pth, found by content).
pub fn open(path: &Path) -> Result<ModelFile> {
    if !path.exists() {
        return Err(Error::new(format!("model {}: no such file", path.display())));
    }
    let mf = ModelFile::open(path).map_err(|e| Error::new(format!("model {e}")))?;
    if let Some(why) = mf.config_mismatch() {
        return Err(Error::new(format!(
            "model {}: the file has no configuration and does not fit the published one: {why}",
            path.display()
        )));
    }
    Ok(mf)
}

/// Binds the model's weights from an opened file.
pub fn load(mf: &ModelFile) -> Result<StreamVggt<'_>> {
    let src = mf;
    StreamVggt::load(mf.config(), &src).map_err(|e| Error::new(format!("model {}: {e}", mf.path().display())))
}
