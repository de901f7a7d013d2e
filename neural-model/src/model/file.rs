//! Self-describing safetensors files: the configuration in the metadata, every tensor checked on
//! load.

use super::*;

impl Model {
    /// Saves the variables and the configuration (as metadata) to a safetensors file, atomically.
    pub fn save(&self, path: &Path) -> Result<(), ModelError> {
        self.save_with(path, &[])
    }

    /// [`Model::save`] with extra metadata entries (for example a checkpoint's step).
    pub fn save_with(&self, path: &Path, extra: &[(&str, String)]) -> Result<(), ModelError> {
        let vars = self.sorted_vars();
        let tensors: Vec<(String, Tensor)> = vars
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect();
        let config = toml::to_string(&self.config)?;
        let mut metadata = HashMap::from([
            ("voxtau_model".to_owned(), config),
            ("format".to_owned(), "voxtau-model-1".to_owned()),
        ]);
        for (k, v) in extra {
            metadata.insert((*k).to_owned(), v.clone());
        }
        let bytes =
            safetensors::serialize(tensors.iter().map(|(k, t)| (k.as_str(), t)), Some(metadata))
                .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        voxel_grid::files::write_atomically(path, |w| std::io::Write::write_all(w, &bytes))?;
        Ok(())
    }

    /// Loads a model saved by [`Model::save`], checking the format, the config and every tensor.
    pub fn load(path: &Path) -> Result<Self, ModelError> {
        Ok(Self::load_with_metadata(path)?.0)
    }

    /// [`Model::load`], also returning the file's metadata.
    pub fn load_with_metadata(path: &Path) -> Result<(Self, HashMap<String, String>), ModelError> {
        let bytes = std::fs::read(path).map_err(|source| voxel_grid::io::IoError::Read {
            path: path.to_owned(),
            source,
        })?;
        Self::from_bytes(&bytes, path)
    }

    /// A model from the bytes of a file saved by [`Model::save`]; `path` names it in errors
    /// (for example a model built into a binary).
    pub fn from_bytes(
        bytes: &[u8],
        path: &Path,
    ) -> Result<(Self, HashMap<String, String>), ModelError> {
        let bad = bad_model_file(path);
        let info = safetensors_metadata(bytes, &bad)?;
        if crate::brick::BrickModel::is_brick_model(bytes) {
            return Err(bad(
                "it is a brick model (voxtau train-bricks), read by the compositor with --brick 8; this command needs a cube model (voxtau train)".to_owned(),
            ));
        }
        if info.get("format").map(String::as_str) != Some("voxtau-model-1") {
            return Err(bad(
                "no voxtau-model-1 format tag in its metadata".to_owned()
            ));
        }
        let config_text = info
            .get("voxtau_model")
            .ok_or_else(|| bad("no model configuration in its metadata".to_owned()))?;
        let config: ModelConfig = toml::from_str(config_text)
            .map_err(|e| bad(format!("its configuration is malformed: {e}")))?;
        let model = Self::build(config).map_err(|e| bad(e.to_string()))?;
        let stored = candle_core::safetensors::load_buffer(bytes, &model.device)
            .map_err(|e| bad(e.to_string()))?;
        set_checked(&stored, model.sorted_vars(), "the config needs", &bad)?;
        if stored.len() != model.sorted_vars().len() {
            return Err(bad(format!(
                "{} tensors stored, the config has {}",
                stored.len(),
                model.sorted_vars().len()
            )));
        }
        Ok((model, info))
    }
}

/// Writes `vars` (sorted by name) and `metadata` to a safetensors file at `path`, atomically:
/// the save of the brick and level-of-detail models.
pub(crate) fn save_weights(
    path: &Path,
    vars: &[(String, candle_core::Var)],
    metadata: HashMap<String, String>,
) -> Result<(), ModelError> {
    let bytes = safetensors::serialize(
        vars.iter().map(|(k, v)| (k.as_str(), v.as_tensor())),
        Some(metadata),
    )
    .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
    voxel_grid::files::write_atomically(path, |w| std::io::Write::write_all(w, &bytes))?;
    Ok(())
}

/// The bytes of the model file at `path`.
pub(crate) fn read_model_file(path: &Path) -> Result<Vec<u8>, ModelError> {
    Ok(
        std::fs::read(path).map_err(|source| voxel_grid::io::IoError::Read {
            path: path.to_owned(),
            source,
        })?,
    )
}

/// Sets `vars` from the tensors of a saved file's `bytes`: exactly as many as the model has
/// (`model` names it, as in "a brick model"), each checked by [`set_checked`].
pub(crate) fn load_weights(
    bytes: &[u8],
    device: &candle_core::Device,
    vars: Vec<(String, candle_core::Var)>,
    model: &str,
    hidden: usize,
    bad: &dyn Fn(String) -> ModelError,
) -> Result<(), ModelError> {
    let stored =
        candle_core::safetensors::load_buffer(bytes, device).map_err(|e| bad(e.to_string()))?;
    if stored.len() != vars.len() {
        return Err(bad(format!(
            "{} tensors stored, {model} has {}",
            stored.len(),
            vars.len()
        )));
    }
    set_checked(
        &stored,
        vars,
        &format!("{model} of width {hidden} needs"),
        bad,
    )
}

/// Sets every variable from its stored tensor, checking that it is there, has the variable's
/// shape (`needs` says who asks for it, as in "the config needs") and holds only finite weights
/// within ±[`MAX_WEIGHT`]; `bad` makes the error that names the file.
pub(crate) fn set_checked(
    stored: &HashMap<String, Tensor>,
    vars: Vec<(String, candle_core::Var)>,
    needs: &str,
    bad: &dyn Fn(String) -> ModelError,
) -> Result<(), ModelError> {
    for (name, var) in vars {
        let tensor = stored
            .get(&name)
            .ok_or_else(|| bad(format!("tensor '{name}' is missing")))?;
        if tensor.dims() != var.dims() {
            return Err(bad(format!(
                "tensor '{name}' has shape {:?}, {needs} {:?}",
                tensor.dims(),
                var.dims()
            )));
        }
        let tensor = tensor.to_dtype(DType::F32)?;
        let values = tensor.flatten_all()?.to_vec1::<f32>()?;
        if let Some((i, v)) = values
            .iter()
            .enumerate()
            .find(|(_, v)| !v.is_finite() || v.abs() > MAX_WEIGHT)
        {
            return Err(bad(format!(
                "tensor '{name}' holds {v} at element {i}; every weight must be finite, within ±{MAX_WEIGHT:e}"
            )));
        }
        var.set(&tensor)?;
    }
    Ok(())
}

/// The error of a model file at `path` that cannot be read, for each reason given.
pub(crate) fn bad_model_file(path: &Path) -> impl Fn(String) -> ModelError + '_ {
    move |reason| ModelError::BadModelFile {
        path: path.to_owned(),
        reason,
    }
}

/// The metadata of a safetensors file's header (empty when it has none), or `bad`'s error.
pub(crate) fn safetensors_metadata(
    bytes: &[u8],
    bad: &impl Fn(String) -> ModelError,
) -> Result<HashMap<String, String>, ModelError> {
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes)
        .map_err(|e| bad(format!("not a safetensors file ({e})")))?;
    Ok(meta.metadata().clone().unwrap_or_default())
}
