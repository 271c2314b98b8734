//! Bootstrap ensembles: `K` members of one kind, each trained on a resample of the training
//! episodes (the validation episodes are held out first, the same for every member), so that an
//! evaluation can measure how much the answer depends on the particular data; and the
//! length-prefixed container that holds several weight blobs in one.

use ope_core::seeding::{stream_seed, Stream};
use ope_core::{Checkpoint, ControlFlow, Dataset, ModelError, TrainingMonitor, TrainingProgress};
use ope_nn::{EpisodeSplit, TrainingData};
use serde::{Deserialize, Serialize};

use crate::TrainedMember;

const CONTAINER_MAGIC: &[u8; 8] = b"OPEENS01";

/// Concatenates blobs with their lengths.
pub(crate) fn pack(blobs: &[&[u8]]) -> Vec<u8> {
    let mut out = Vec::with_capacity(16 + blobs.iter().map(|b| b.len() + 8).sum::<usize>());
    out.extend_from_slice(CONTAINER_MAGIC);
    out.extend_from_slice(&(blobs.len() as u64).to_le_bytes());
    for b in blobs {
        out.extend_from_slice(&(b.len() as u64).to_le_bytes());
        out.extend_from_slice(b);
    }
    out
}

/// The inverse of [`pack`]; every length is checked against the bytes there are.
pub(crate) fn unpack(bytes: &[u8]) -> Result<Vec<&[u8]>, ModelError> {
    let corrupt = |why: &str| ModelError::Checkpoint(format!("ensemble container: {why}"));
    let rest = bytes.strip_prefix(CONTAINER_MAGIC.as_slice()).ok_or_else(|| corrupt("missing header"))?;
    let read_u64 = |b: &[u8]| -> Result<u64, ModelError> {
        Ok(u64::from_le_bytes(b.get(..8).ok_or_else(|| corrupt("truncated"))?.try_into().expect("8 bytes")))
    };
    let count = read_u64(rest)? as usize;
    let mut rest = &rest[8..];
    let mut blobs = Vec::with_capacity(count.min(1024));
    for _ in 0..count {
        let len = read_u64(rest)? as usize;
        rest = &rest[8..];
        if rest.len() < len {
            return Err(corrupt("truncated"));
        }
        blobs.push(&rest[..len]);
        rest = &rest[len..];
    }
    if !rest.is_empty() {
        return Err(corrupt("trailing bytes"));
    }
    Ok(blobs)
}

/// Where an interrupted ensemble training stood (the JSON state of its checkpoints).
#[derive(Debug, Serialize, Deserialize)]
struct EnsembleProgress {
    /// The member being trained.
    member: usize,
    /// Config JSON of the members already finished (their weights come first in the container).
    completed: Vec<String>,
    /// The current member's own checkpoint, when it has one (its weights come last).
    inner: Option<(u64, String)>,
}

/// Reports a member's progress as part of the whole ensemble and wraps its checkpoints.
struct MemberMonitor<'a> {
    outer: &'a mut dyn TrainingMonitor,
    member: usize,
    members: usize,
    member_total: u64,
    completed: &'a [TrainedMember],
}

impl MemberMonitor<'_> {
    fn global_step(&self, step: u64) -> u64 {
        self.member as u64 * self.member_total + step
    }
}

impl TrainingMonitor for MemberMonitor<'_> {
    fn progress(&mut self, p: &TrainingProgress) -> ControlFlow {
        self.member_total = p.total_steps;
        let progress = TrainingProgress {
            stage: format!("member {}/{}: {}", self.member + 1, self.members, p.stage),
            step: self.global_step(p.step),
            total_steps: p.total_steps * self.members as u64,
            train_loss: p.train_loss,
            validation_loss: p.validation_loss,
        };
        self.outer.progress(&progress)
    }

    fn should_stop(&mut self) -> bool {
        self.outer.should_stop()
    }

    fn checkpoint(&mut self, c: Checkpoint) {
        let state = EnsembleProgress {
            member: self.member,
            completed: self.completed.iter().map(|m| m.config_json.clone()).collect(),
            inner: Some((c.step, c.state)),
        };
        let mut blobs: Vec<&[u8]> = self.completed.iter().map(|m| m.weights.as_slice()).collect();
        blobs.push(&c.weights);
        let weights = pack(&blobs);
        self.outer.checkpoint(Checkpoint {
            step: self.global_step(c.step),
            weights,
            state: serde_json::to_string(&state).expect("plain data"),
        });
    }
}

/// Trains `members` members with `train_one(data, seed, monitor, resume)`: member `k` on
/// `split.bootstrap(seed, k)` with its own seed, resuming from an ensemble checkpoint when given.
pub(crate) fn train(
    members: usize,
    split: &EpisodeSplit,
    dataset: &Dataset,
    seed: u64,
    monitor: &mut dyn TrainingMonitor,
    resume: Option<&Checkpoint>,
    mut train_one: impl FnMut(
        &TrainingData,
        u64,
        &mut dyn TrainingMonitor,
        Option<&Checkpoint>,
    ) -> Result<TrainedMember, ModelError>,
) -> Result<Vec<TrainedMember>, ModelError> {
    let mut completed: Vec<TrainedMember> = Vec::with_capacity(members);
    let mut inner_resume = None;
    let mut start = 0;
    if let Some(c) = resume {
        let progress: EnsembleProgress = serde_json::from_str(&c.state)
            .map_err(|e| ModelError::Checkpoint(format!("ensemble checkpoint state: {e}")))?;
        let blobs = unpack(&c.weights)?;
        if blobs.len() != progress.completed.len() + usize::from(progress.inner.is_some()) || progress.member > members
        {
            return Err(ModelError::Checkpoint("ensemble checkpoint does not fit this job".into()));
        }
        for (config_json, weights) in progress.completed.iter().zip(&blobs) {
            completed.push(TrainedMember {
                config_json: config_json.clone(),
                weights: weights.to_vec(),
                metrics: serde_json::Value::Null,
            });
        }
        if let Some((step, state)) = progress.inner {
            inner_resume = Some(Checkpoint { step, weights: blobs[blobs.len() - 1].to_vec(), state });
        }
        start = progress.member;
    }
    for index in start..members {
        let data = split.bootstrap(seed, index).select(dataset);
        let trained = {
            let mut wrapped =
                MemberMonitor { outer: &mut *monitor, member: index, members, member_total: 0, completed: &completed };
            let member_seed = stream_seed(seed, Stream::Member, index as u64);
            train_one(&data, member_seed, &mut wrapped, inner_resume.take().as_ref())?
        };
        completed.push(trained);
        // A checkpoint between members: a crash now does not train the finished ones again.
        let state = EnsembleProgress {
            member: index + 1,
            completed: completed.iter().map(|m| m.config_json.clone()).collect(),
            inner: None,
        };
        let blobs: Vec<&[u8]> = completed.iter().map(|m| m.weights.as_slice()).collect();
        monitor.checkpoint(Checkpoint {
            step: 0,
            weights: pack(&blobs),
            state: serde_json::to_string(&state).expect("plain data"),
        });
    }
    Ok(completed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn containers_round_trip_and_reject_damage() {
        let packed = pack(&[b"abc", b"", b"defg"]);
        assert_eq!(unpack(&packed).unwrap(), vec![b"abc".as_slice(), b"", b"defg"]);
        assert!(unpack(&packed[..packed.len() - 1]).is_err());
        assert!(unpack(&[packed.as_slice(), b"x"].concat()).is_err());
        assert!(unpack(b"garbage").is_err());
    }
}
