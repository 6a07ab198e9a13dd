//! The models that ship with echovla, and which one `--model` names: `echovla-mini` (the default, a
//! small checkpoint trained on the synthetic driving world, in `models/echovla-mini/`), `demo` (random
//! weights, built in memory), or any other directory / cached repo id.

use std::path::{Path, PathBuf};

use candle_core::Device;

use super::{Pipeline, PipelineError};
use crate::weights::LoadOptions;

/// The default model's name (and its directory's name under `models/`).
pub const MINI_MODEL_NAME: &str = "echovla-mini";
/// What `--model` says to get the random-weights demo model.
pub const DEMO_ALIAS: &str = "demo";

/// Which model a `--model` value (or its absence) names.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ModelChoice {
    /// The bundled trained model, at the directory found for it.
    Mini(PathBuf),
    /// The random-weights demo model.
    Demo,
    /// A directory or an `org/name` repo id in the local HF cache.
    Checkpoint(String),
}

/// `None` and `echovla-mini` name the bundled model, `demo` the random one; anything else is a
/// checkpoint. A directory that exists under one of those names is taken as the directory.
pub fn choose(model: Option<&str>) -> Result<ModelChoice, PipelineError> {
    match model {
        Some(m) if Path::new(m).is_dir() => Ok(ModelChoice::Checkpoint(m.to_string())),
        Some(DEMO_ALIAS) => Ok(ModelChoice::Demo),
        None | Some(MINI_MODEL_NAME) => {
            let candidates = mini_candidates();
            match candidates.iter().find(|d| d.join("config.json").is_file()) {
                Some(dir) => Ok(ModelChoice::Mini(dir.clone())),
                None => Err(PipelineError::BuiltinModelMissing {
                    searched: candidates
                        .iter()
                        .map(|d| d.display().to_string())
                        .collect::<Vec<_>>()
                        .join(", "),
                }),
            }
        }
        Some(other) => Ok(ModelChoice::Checkpoint(other.to_string())),
    }
}

/// Where the bundled model may be, in order: `ECHOVLA_MINI_DIR`; beside the executable and up to
/// three folders above it (a `target/release` build inside the repository); the Docker image's
/// `/opt/echovla/models`; the source tree this binary was built from.
fn mini_candidates() -> Vec<PathBuf> {
    let mut dirs = Vec::new();
    if let Some(dir) = std::env::var_os("ECHOVLA_MINI_DIR") {
        dirs.push(PathBuf::from(dir));
    }
    if let Some(exe_dir) = std::env::current_exe()
        .ok()
        .and_then(|e| e.parent().map(Path::to_path_buf))
    {
        for dir in exe_dir.ancestors().take(4) {
            dirs.push(dir.join("models").join(MINI_MODEL_NAME));
        }
    }
    dirs.push(Path::new("/opt/echovla/models").join(MINI_MODEL_NAME));
    dirs.push(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("models")
            .join(MINI_MODEL_NAME),
    );
    dirs.dedup();
    dirs
}

impl Pipeline {
    /// Loads the model `--model` names (see [`choose`]).
    pub fn open(
        model: Option<&str>,
        device: &Device,
        opts: &LoadOptions,
    ) -> Result<Pipeline, PipelineError> {
        match choose(model)? {
            ModelChoice::Demo if opts.lora.is_some() => Err(PipelineError::InvalidRequest(
                "--lora needs a real checkpoint (the demo model has random weights)".into(),
            )),
            ModelChoice::Demo if opts.quant.is_some() => Err(PipelineError::InvalidRequest(
                "--quant needs a checkpoint (the demo model is built in memory, in floats)".into(),
            )),
            ModelChoice::Demo => Pipeline::demo(device),
            ModelChoice::Mini(dir) => {
                let mut pipeline = Pipeline::load(&dir.to_string_lossy(), device, opts)?;
                pipeline.name = MINI_MODEL_NAME.to_string();
                pipeline.constrain_cot_by_default = true;
                Ok(pipeline)
            }
            ModelChoice::Checkpoint(model) => Pipeline::load(&model, device, opts),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_pick_the_builtin_models() {
        assert_eq!(choose(Some("demo")).unwrap(), ModelChoice::Demo);
        assert_eq!(
            choose(Some("org/name")).unwrap(),
            ModelChoice::Checkpoint("org/name".into())
        );
        // A directory is a directory, whatever its name.
        let dir = tempfile::tempdir().unwrap();
        let demo = dir.path().join("demo");
        std::fs::create_dir(&demo).unwrap();
        let demo = demo.to_string_lossy().to_string();
        assert_eq!(
            choose(Some(&demo)).unwrap(),
            ModelChoice::Checkpoint(demo.clone())
        );
    }
}
