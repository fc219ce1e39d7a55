//! Opening a model file and binding the model from it, with errors that name the file.

use crate::error::{Error, Result};
use ivggt_core::model::StreamVggt;
use ivggt_core::ModelConfig;
use ivggt_quant::ModelFile;
use std::path::Path;

/// Reads a configuration JSON (the fields of upstream's model config, as `tiny_config.json`).
pub fn read_config(path: &Path) -> Result<ModelConfig> {
    let s = std::fs::read_to_string(path)
        .map_err(|e| Error::io("cannot read configuration", path, e))?;
    ivggt_quant::config_from_json(&s)
        .map_err(|e| Error::new(format!("configuration {}: {}", path.display(), e.problem)))
}

/// An opened model file and the configuration to bind it with.
pub struct Opened {
    pub file: ModelFile,
    pub config: ModelConfig,
}

/// Opens a model file (safetensors or .pth, found by content). `config` overrides the file's
/// own configuration (needed for an upstream checkpoint of other than the published shapes).
pub fn open(path: &Path, config: Option<&Path>) -> Result<Opened> {
    if !path.exists() {
        return Err(Error::new(format!(
            "model {}: no such file",
            path.display()
        )));
    }
    if path.is_dir() {
        return Err(Error::new(format!(
            "model {}: is a folder, not a model file",
            path.display()
        )));
    }
    let explicit = config.map(read_config).transpose()?;
    let file = ModelFile::open(path).map_err(|e| Error::new(format!("model {e}")))?;
    let config = match explicit {
        Some(c) => c,
        None => {
            if let Some(why) = file.config_mismatch() {
                return Err(Error::new(format!(
                    "model {}: the file has no configuration and does not fit the published one: {why} (give it with --config FILE.json)",
                    path.display()
                )));
            }
            file.config()
        }
    };
    Ok(Opened { file, config })
}

/// Binds the model's weights from an opened file.
pub fn load(o: &Opened) -> Result<StreamVggt<'_>> {
    let src = &o.file;
    StreamVggt::load(o.config, &src)
        .map_err(|e| Error::new(format!("model {}: {e}", o.file.path().display())))
}
