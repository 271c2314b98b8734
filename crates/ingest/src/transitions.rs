//! The D4RL/Minari transition arrays, however they were stored (NPZ, HDF5), made into a dataset:
//! one row per transition; an episode ends at a terminal or a timeout, or at the last row. The rows
//! go through [`StepsBuilder`] as a Step stream would, so the same checks apply and errors name the
//! row.

use ope_core::Dataset;
use ope_proto::v1::Step;

use crate::{IngestError, StepsBuilder};

/// One array: its values as `f64` and its shape.
pub(crate) struct Array {
    pub values: Vec<f64>,
    pub shape: Vec<u64>,
}

/// How a format names a bad array (`NPZ array `x``, `HDF5 dataset `x``).
pub(crate) type ArrayError = dyn Fn(&str, String) -> IngestError;

/// The arrays of one file; `log_probs` with the name it was found under.
pub(crate) struct TransitionArrays {
    pub observations: Array,
    pub actions: Array,
    pub rewards: Array,
    pub next_observations: Array,
    pub terminals: Array,
    pub timeouts: Option<Array>,
    pub log_probs: Option<(&'static str, Array)>,
}

/// `(rows, width)` of an array that must be `(rows,)` or `(rows, width)`.
fn rows_and_width(
    name: &str,
    a: &Array,
    rows: Option<usize>,
    error: &ArrayError,
) -> Result<(usize, usize), IngestError> {
    let (n, width) = match a.shape[..] {
        [n] => (n as usize, 1),
        [n, w] => (n as usize, w as usize),
        _ => return Err(error(name, format!("has shape {:?}; expected (rows,) or (rows, width)", a.shape))),
    };
    if let Some(rows) = rows {
        if n != rows {
            return Err(error(name, format!("has {n} rows; observations has {rows}")));
        }
    }
    Ok((n, width))
}

impl TransitionArrays {
    /// Checks the shapes against each other and builds the dataset, at most `max_steps` rows and
    /// `max_dataset_bytes` of columns.
    pub fn into_dataset(
        self,
        max_steps: usize,
        max_dataset_bytes: usize,
        error: &ArrayError,
    ) -> Result<Dataset, IngestError> {
        let (rows, od) = rows_and_width("observations", &self.observations, None, error)?;
        let (_, ad) = rows_and_width("actions", &self.actions, Some(rows), error)?;
        let (_, reward_width) = rows_and_width("rewards", &self.rewards, Some(rows), error)?;
        let (_, next_width) = rows_and_width("next_observations", &self.next_observations, Some(rows), error)?;
        if reward_width != 1 {
            return Err(error("rewards", format!("has {reward_width} columns; expected one reward per row")));
        }
        if next_width != od {
            return Err(error("next_observations", format!("is {next_width} wide; observations is {od}")));
        }
        let flags = [("terminals", Some(&self.terminals)), ("timeouts", self.timeouts.as_ref())];
        for (name, a) in
            flags.iter().filter_map(|(n, a)| a.map(|a| (*n, a))).chain(self.log_probs.as_ref().map(|(n, a)| (*n, a)))
        {
            let (_, width) = rows_and_width(name, a, Some(rows), error)?;
            if width != 1 {
                return Err(error(name, format!("has {width} columns; expected one value per row")));
            }
        }

        let mut builder = StepsBuilder::new(max_steps).with_max_bytes(max_dataset_bytes);
        let (mut episode, mut t) = (0usize, 0u32);
        let floats = |a: &Array, i: usize, w: usize| a.values[i * w..(i + 1) * w].iter().map(|&v| v as f32).collect();
        for i in 0..rows {
            let terminal = self.terminals.values[i] != 0.0;
            let timeout = self.timeouts.as_ref().is_some_and(|a| a.values[i] != 0.0);
            let ends = terminal || timeout || i + 1 == rows;
            builder.push(Step {
                episode_id: episode.to_string(),
                t,
                observation: floats(&self.observations, i, od),
                action: floats(&self.actions, i, ad),
                reward: self.rewards.values[i] as f32,
                next_observation: floats(&self.next_observations, i, od),
                terminal,
                truncated: ends && !terminal,
                behavior_log_prob: self.log_probs.as_ref().map(|(_, a)| a.values[i]),
            })?;
            (episode, t) = if ends { (episode + 1, 0) } else { (episode, t + 1) };
        }
        Ok(builder.finish()?)
    }
}
