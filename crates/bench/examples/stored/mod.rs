//! What the diagnostic examples share: a task folder's targets and logged dataset, and a model
//! stored by the service (its `config_json` and weights blob, from the `models` and
//! `model_weights` tables of its database) loaded back.

// Every example compiles this module on its own and uses only part of it.
#![allow(dead_code)]

use std::path::Path;
use std::sync::Arc;

use ope_bench::{load_task, Task};
use ope_core::{Dataset, TransitionModel};
use ope_ingest::{read_mcap, McapLimits};
use ope_registry::{load, Kind, LoadOptions, LoadedModel};

pub type Error = Box<dyn std::error::Error>;

/// The task in `task_dir` and its logged dataset.
pub fn task_and_data(task_dir: &str) -> Result<(Task, Dataset), Error> {
    let task = load_task(Path::new(task_dir))?;
    let data = read_mcap(&std::fs::read(&task.dataset)?, McapLimits::default())?.dataset;
    Ok((task, data))
}

/// The members of the stored transition model of kind `kind` (one, or an ensemble's).
pub fn transition_members(kind: &str, config: &str, weights: &str) -> Result<Vec<Arc<dyn TransitionModel>>, Error> {
    let loaded = load(
        kind.parse::<Kind>()?,
        &std::fs::read_to_string(config)?,
        &std::fs::read(weights)?,
        &LoadOptions::default(),
    )?;
    match loaded {
        LoadedModel::Transition(members) => Ok(members),
        _ => Err("not a transition model".into()),
    }
}

/// `rollouts` start states drawn with `rng` from the first states of `data`'s episodes, as an
/// evaluation from the dataset's episode starts draws them (row-major).
pub fn episode_starts(data: &Dataset, rollouts: usize, rng: &mut impl rand::Rng) -> Vec<f32> {
    let od = data.observation_dim;
    let starts = &data.episode_offsets[..data.episode_offsets.len() - 1];
    (0..rollouts)
        .flat_map(|_| {
            let o = starts[rng.random_range(0..starts.len())];
            data.observations[o * od..(o + 1) * od].to_vec()
        })
        .collect()
}
