//! Shards of an evaluation: parts of its rollouts that workers run in parallel, claimed under a
//! lease as jobs are, and merged by the evaluation's server once all are done.

use std::time::Duration;

use sqlx::any::AnyRow;
use sqlx::{AssertSqlSafe, Row};

use crate::db::{duration_ms, now_ms};
use crate::{EvaluationId, Store, StoreError};

/// Claims of one shard: a shard whose lease expired this many times (each worker died or stopped
/// while running it) fails, and with it the evaluation.
pub const MAX_SHARD_ATTEMPTS: i64 = 3;

/// A shard handed to a worker by [`Store::claim_shard`].
#[derive(Debug, Clone, PartialEq)]
pub struct ShardTask {
    /// The evaluation it is part of.
    pub evaluation_id: EvaluationId,
    /// Its index among the evaluation's shards, from 0.
    pub index: u32,
    /// What to run, as its evaluation's server described it.
    pub task_json: String,
    /// Claims of the shard so far, this one included.
    pub attempts: u32,
}

/// Where an evaluation's shards stand, for its server ([`Store::shard_progress`]).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ShardProgress {
    /// Shards of the evaluation.
    pub total: u32,
    /// Shards done, with their outcome stored.
    pub done: u32,
    /// Rollouts done over all shards, as their workers last reported.
    pub rollouts_done: u64,
    /// The first failed shard and its error, if any.
    pub failed: Option<(u32, String)>,
}

fn shard_task_from_row(row: &AnyRow) -> Result<ShardTask, StoreError> {
    let index: i64 = row.try_get("shard_index")?;
    let attempts: i64 = row.try_get("attempts")?;
    Ok(ShardTask {
        evaluation_id: EvaluationId(row.try_get("evaluation_id")?),
        index: u32::try_from(index).map_err(|_| StoreError::Corrupt(format!("shard index {index}")))?,
        task_json: row.try_get("task_json")?,
        attempts: attempts.clamp(0, i64::from(u32::MAX)) as u32,
    })
}

impl Store {
    /// Stores the shards of a running evaluation, `tasks[k]` describing shard `k`, all queued.
    pub async fn queue_shards(&self, evaluation_id: EvaluationId, tasks: &[String]) -> Result<(), StoreError> {
        let _timed = self.timed("queue_shards");
        let now = now_ms();
        let mut tx = self.begin_write().await?;
        for (index, task) in tasks.iter().enumerate() {
            let inserted = sqlx::query(
                "INSERT INTO evaluation_shards (evaluation_id, shard_index, task_json, state, updated_at) \
                 SELECT id, $2, $3, 'queued', $4 FROM evaluations WHERE id = $1 AND state = 'running'",
            )
            .bind(evaluation_id.0)
            .bind(index as i64)
            .bind(task)
            .bind(now)
            .execute(&mut *tx)
            .await?;
            if inserted.rows_affected() != 1 {
                return Err(StoreError::FailedPrecondition(format!(
                    "evaluation {evaluation_id} is not running: no shards queued"
                )));
            }
        }
        tx.commit().await?;
        Ok(())
    }

    /// Takes the first claimable shard for `worker_id` (of `evaluation` only, when given): a
    /// queued one of a running evaluation, or one whose worker let its lease expire. It is owned
    /// by `worker_id` until `lease` from now ([`Store::shard_heartbeat`] extends it). A shard
    /// whose lease expired [`MAX_SHARD_ATTEMPTS`] times is failed instead. Claims are atomic
    /// across processes as job claims are (Postgres: `FOR UPDATE SKIP LOCKED`).
    pub async fn claim_shard(
        &self,
        worker_id: &str,
        lease: Duration,
        evaluation: Option<EvaluationId>,
    ) -> Result<Option<ShardTask>, StoreError> {
        let _timed = self.timed("claim_shard");
        let now = now_ms();
        let skip_locked = self.skip_locked("s");
        let mut tx = self.begin_row_locking().await?;
        sqlx::query(AssertSqlSafe(format!(
            "UPDATE evaluation_shards SET state = 'failed', lease_expires_at = NULL, updated_at = $1, \
             error = 'lease expired ' || attempts || ' times (last held by worker ' || COALESCE(worker_id, '?') || ')' \
             WHERE (evaluation_id, shard_index) IN (SELECT s.evaluation_id, s.shard_index FROM evaluation_shards s \
                 WHERE s.state = 'running' AND s.lease_expires_at < $1 AND s.attempts >= $2{skip_locked})"
        )))
        .bind(now)
        .bind(MAX_SHARD_ATTEMPTS)
        .execute(&mut *tx)
        .await?;
        let row = sqlx::query(AssertSqlSafe(format!(
            "UPDATE evaluation_shards SET state = 'running', worker_id = $1, lease_expires_at = $2, \
             attempts = attempts + 1, rollouts_done = 0, updated_at = $3 \
             WHERE (evaluation_id, shard_index) = (SELECT s.evaluation_id, s.shard_index FROM evaluation_shards s \
                 JOIN evaluations e ON e.id = s.evaluation_id \
                 WHERE e.state = 'running' AND (s.state = 'queued' OR (s.state = 'running' AND s.lease_expires_at < $3)) \
                 AND ($4 IS NULL OR s.evaluation_id = $4) \
                 ORDER BY s.evaluation_id, s.shard_index LIMIT 1{skip_locked}) \
             RETURNING evaluation_id, shard_index, task_json, attempts"
        )))
        .bind(worker_id)
        .bind(now.saturating_add(duration_ms(lease)))
        .bind(now)
        .bind(evaluation.map(|e| e.0))
        .fetch_optional(&mut *tx)
        .await?;
        tx.commit().await?;
        row.as_ref().map(shard_task_from_row).transpose()
    }

    /// Extends `worker_id`'s lease on a running shard to `lease` from now and records its
    /// rollouts done; `false` (nothing written) when the worker no longer owns it, or its
    /// evaluation ended: the worker should stop.
    pub async fn shard_heartbeat(
        &self,
        evaluation_id: EvaluationId,
        index: u32,
        worker_id: &str,
        lease: Duration,
        rollouts_done: u64,
    ) -> Result<bool, StoreError> {
        let _timed = self.timed("shard_heartbeat");
        let now = now_ms();
        let done = sqlx::query(
            "UPDATE evaluation_shards SET lease_expires_at = $1, rollouts_done = $2, updated_at = $3 \
             WHERE evaluation_id = $4 AND shard_index = $5 AND worker_id = $6 AND state = 'running' \
             AND EXISTS (SELECT 1 FROM evaluations e WHERE e.id = $4 AND e.state = 'running')",
        )
        .bind(now.saturating_add(duration_ms(lease)))
        .bind(rollouts_done.min(i64::MAX as u64) as i64)
        .bind(now)
        .bind(evaluation_id.0)
        .bind(i64::from(index))
        .bind(worker_id)
        .execute(&self.pool)
        .await?;
        Ok(done.rows_affected() == 1)
    }

    /// Stores the outcome of a shard `worker_id` owns: done with `Ok((result_json, rollouts))`,
    /// failed with `Err(error)`. [`StoreError::ShardLost`] (nothing stored) unless the worker
    /// still owns it.
    pub async fn finish_shard(
        &self,
        evaluation_id: EvaluationId,
        index: u32,
        worker_id: &str,
        outcome: Result<(&str, u64), &str>,
    ) -> Result<(), StoreError> {
        let _timed = self.timed("finish_shard");
        let (state, result, rollouts, error) = match outcome {
            Ok((result, rollouts)) => ("done", Some(result), Some(rollouts.min(i64::MAX as u64) as i64), None),
            Err(error) => ("failed", None, None, Some(error)),
        };
        let done = sqlx::query(
            "UPDATE evaluation_shards SET state = $1, result_json = $2, error = $3, lease_expires_at = NULL, \
             updated_at = $4, rollouts_done = COALESCE($8, rollouts_done) \
             WHERE evaluation_id = $5 AND shard_index = $6 AND worker_id = $7 AND state = 'running'",
        )
        .bind(state)
        .bind(result)
        .bind(error)
        .bind(now_ms())
        .bind(evaluation_id.0)
        .bind(i64::from(index))
        .bind(worker_id)
        .bind(rollouts)
        .execute(&self.pool)
        .await?;
        if done.rows_affected() == 0 {
            return Err(StoreError::ShardLost { evaluation_id, index });
        }
        Ok(())
    }

    /// How far the shards of an evaluation are.
    pub async fn shard_progress(&self, evaluation_id: EvaluationId) -> Result<ShardProgress, StoreError> {
        let _timed = self.timed("shard_progress");
        let rows = sqlx::query(
            "SELECT shard_index, state, rollouts_done, error FROM evaluation_shards WHERE evaluation_id = $1 \
             ORDER BY shard_index",
        )
        .bind(evaluation_id.0)
        .fetch_all(&self.pool)
        .await?;
        let mut progress = ShardProgress { total: rows.len() as u32, ..Default::default() };
        for row in &rows {
            let state: String = row.try_get("state")?;
            let rollouts: i64 = row.try_get("rollouts_done")?;
            progress.rollouts_done += rollouts.max(0) as u64;
            match state.as_str() {
                "done" => progress.done += 1,
                "failed" if progress.failed.is_none() => {
                    let index: i64 = row.try_get("shard_index")?;
                    let error: Option<String> = row.try_get("error")?;
                    progress.failed = Some((index as u32, error.unwrap_or_default()));
                }
                _ => {}
            }
        }
        Ok(progress)
    }

    /// The outcomes of every shard of an evaluation, in shard order;
    /// [`StoreError::FailedPrecondition`] unless all are done.
    pub async fn shard_results(&self, evaluation_id: EvaluationId) -> Result<Vec<String>, StoreError> {
        let _timed = self.timed("shard_results");
        let rows = sqlx::query(
            "SELECT shard_index, state, result_json FROM evaluation_shards WHERE evaluation_id = $1 ORDER BY shard_index",
        )
        .bind(evaluation_id.0)
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|row| {
                let index: i64 = row.try_get("shard_index")?;
                match row.try_get::<Option<String>, _>("result_json")? {
                    Some(result) if row.try_get::<String, _>("state")? == "done" => Ok(result),
                    _ => Err(StoreError::FailedPrecondition(format!(
                        "shard {index} of evaluation {evaluation_id} is not done"
                    ))),
                }
            })
            .collect()
    }

    /// Ends the shards of an evaluation that no longer needs them (merged, failed or cancelled):
    /// shards not done are deleted, so no worker claims them, and those done keep only who ran
    /// them (their task and outcome, which can be large, are cleared).
    pub async fn settle_shards(&self, evaluation_id: EvaluationId) -> Result<(), StoreError> {
        let _timed = self.timed("settle_shards");
        let mut tx = self.begin_write().await?;
        sqlx::query("DELETE FROM evaluation_shards WHERE evaluation_id = $1 AND state <> 'done'")
            .bind(evaluation_id.0)
            .execute(&mut *tx)
            .await?;
        sqlx::query("UPDATE evaluation_shards SET task_json = '', result_json = NULL WHERE evaluation_id = $1")
            .bind(evaluation_id.0)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(())
    }

    /// Who ran each settled or running shard of an evaluation, in shard order: `(index, worker)`.
    pub async fn shard_workers(&self, evaluation_id: EvaluationId) -> Result<Vec<(u32, Option<String>)>, StoreError> {
        let _timed = self.timed("shard_workers");
        let rows: Vec<(i64, Option<String>)> = sqlx::query_as(
            "SELECT shard_index, worker_id FROM evaluation_shards WHERE evaluation_id = $1 ORDER BY shard_index",
        )
        .bind(evaluation_id.0)
        .fetch_all(&self.pool)
        .await?;
        Ok(rows.into_iter().map(|(i, w)| (i as u32, w)).collect())
    }
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeSet;

    use super::*;
    use crate::test_support::{small_dataset, temp_store, LONG_LEASE};
    use crate::{CreatedEvaluation, EvaluationOutcome, EvaluationSubject, StoreOptions};

    const SHORT_LEASE: Duration = Duration::from_millis(100);
    const PAST_SHORT_LEASE: Duration = Duration::from_millis(250);

    async fn running_evaluation(store: &Store) -> EvaluationId {
        let dataset = small_dataset(store).await;
        let created = store.create_evaluation(EvaluationSubject::Dataset(dataset), "{}", None, None).await.unwrap();
        let CreatedEvaluation::New(record) = created else { unreachable!("no request key") };
        record.id
    }

    fn tasks(n: usize) -> Vec<String> {
        (0..n).map(|k| format!(r#"{{"shard":{k}}}"#)).collect()
    }

    #[tokio::test]
    async fn shards_are_claimed_once_finished_by_their_owner_and_merged_in_order() {
        let (_db, store) = temp_store(StoreOptions::default()).await;
        let id = running_evaluation(&store).await;
        store.queue_shards(id, &tasks(3)).await.unwrap();
        let first = store.claim_shard("a", LONG_LEASE, None).await.unwrap().unwrap();
        assert_eq!(
            (first.evaluation_id, first.index, first.task_json.as_str(), first.attempts),
            (id, 0, r#"{"shard":0}"#, 1)
        );
        let second = store.claim_shard("b", LONG_LEASE, Some(id)).await.unwrap().unwrap();
        assert_eq!(second.index, 1);
        assert!(store.shard_heartbeat(id, 1, "b", LONG_LEASE, 7).await.unwrap());
        assert!(!store.shard_heartbeat(id, 1, "a", LONG_LEASE, 7).await.unwrap(), "not a's shard");
        let other = running_evaluation(&store).await;
        assert_eq!(store.claim_shard("c", LONG_LEASE, Some(other)).await.unwrap(), None, "no shards of that one");

        store.finish_shard(id, 0, "a", Ok(("r0", 5))).await.unwrap();
        let lost = store.finish_shard(id, 1, "a", Ok(("r1", 5))).await.unwrap_err();
        assert!(matches!(lost, StoreError::ShardLost { index: 1, .. }), "{lost}");
        let progress = store.shard_progress(id).await.unwrap();
        // Shard 0's five rollouts (stored with its outcome) and shard 1's seven so far.
        assert_eq!(progress, ShardProgress { total: 3, done: 1, rollouts_done: 12, failed: None });
        assert!(matches!(store.shard_results(id).await, Err(StoreError::FailedPrecondition(_))));
        store.finish_shard(id, 1, "b", Ok(("r1", 5))).await.unwrap();
        let third = store.claim_shard("a", LONG_LEASE, None).await.unwrap().unwrap();
        store.finish_shard(id, third.index, "a", Ok(("r2", 5))).await.unwrap();
        assert_eq!(store.shard_results(id).await.unwrap(), ["r0", "r1", "r2"]);
        assert_eq!(store.claim_shard("a", LONG_LEASE, None).await.unwrap(), None);

        store.settle_shards(id).await.unwrap();
        let workers = store.shard_workers(id).await.unwrap();
        assert_eq!(workers, [(0, Some("a".into())), (1, Some("b".into())), (2, Some("a".into()))]);
    }

    #[tokio::test]
    async fn an_expired_shard_is_claimed_again_and_fails_after_its_attempts() {
        let (_db, store) = temp_store(StoreOptions::default()).await;
        let id = running_evaluation(&store).await;
        store.queue_shards(id, &tasks(1)).await.unwrap();
        for attempt in 1..=MAX_SHARD_ATTEMPTS as u32 {
            let claimed = store.claim_shard(&format!("w{attempt}"), SHORT_LEASE, None).await.unwrap().unwrap();
            assert_eq!(claimed.attempts, attempt);
            tokio::time::sleep(PAST_SHORT_LEASE).await;
        }
        let lost = store.finish_shard(id, 0, "w1", Ok(("late", 1))).await.unwrap_err();
        assert!(matches!(lost, StoreError::ShardLost { .. }), "the first worker's lease is long gone");
        assert_eq!(store.claim_shard("w4", SHORT_LEASE, None).await.unwrap(), None);
        let failed = store.shard_progress(id).await.unwrap().failed.expect("a failed shard");
        assert_eq!(failed.0, 0);
        assert!(failed.1.contains("lease expired 3 times (last held by worker w3)"), "{}", failed.1);
    }

    #[tokio::test]
    async fn shards_of_an_ended_evaluation_are_neither_queued_nor_claimed_and_settle_away() {
        let (_db, store) = temp_store(StoreOptions::default()).await;
        let id = running_evaluation(&store).await;
        store.queue_shards(id, &tasks(2)).await.unwrap();
        let claimed = store.claim_shard("a", LONG_LEASE, None).await.unwrap().unwrap();
        store.finish_shard(id, claimed.index, "a", Err("policy failed")).await.unwrap();
        assert_eq!(store.shard_progress(id).await.unwrap().failed, Some((0, "policy failed".into())));
        store.finish_evaluation(id, &EvaluationOutcome::Cancelled, None).await.unwrap();
        assert_eq!(store.claim_shard("b", LONG_LEASE, None).await.unwrap(), None, "its evaluation ended");
        assert!(!store.shard_heartbeat(id, 0, "a", LONG_LEASE, 1).await.unwrap());
        let refused = store.queue_shards(id, &tasks(1)).await.unwrap_err();
        assert!(matches!(refused, StoreError::FailedPrecondition(_)), "{refused}");
        store.settle_shards(id).await.unwrap();
        assert_eq!(store.shard_progress(id).await.unwrap().total, 0, "nothing done is kept");

        // A restarting server fails what was running, and the shards no one will merge go.
        let orphaned = running_evaluation(&store).await;
        store.queue_shards(orphaned, &tasks(2)).await.unwrap();
        store.claim_shard("a", LONG_LEASE, None).await.unwrap().unwrap();
        assert_eq!(store.fail_running_evaluations("the server stopped", 14).await.unwrap(), 1);
        assert_eq!(store.shard_progress(orphaned).await.unwrap().total, 0);
    }

    /// Two pools (two processes) claiming at once never share a shard.
    #[tokio::test(flavor = "multi_thread", worker_threads = 4)]
    async fn concurrent_shard_claimers_never_share_a_shard() {
        let (db, first) = temp_store(StoreOptions::default()).await;
        let second = Store::open(db.location(), StoreOptions::default()).await.unwrap();
        let id = running_evaluation(&first).await;
        first.queue_shards(id, &tasks(30)).await.unwrap();
        let claimers: Vec<_> = (0..6)
            .map(|worker| {
                let store = if worker % 2 == 0 { first.clone() } else { second.clone() };
                tokio::spawn(async move {
                    let name = format!("w{worker}");
                    let mut mine = Vec::new();
                    while let Some(shard) = store.claim_shard(&name, LONG_LEASE, None).await.unwrap() {
                        store.finish_shard(shard.evaluation_id, shard.index, &name, Ok(("r", 1))).await.unwrap();
                        mine.push(shard.index);
                    }
                    mine
                })
            })
            .collect();
        let mut claimed = Vec::new();
        for claimer in claimers {
            claimed.extend(claimer.await.unwrap());
        }
        let unique: BTreeSet<u32> = claimed.iter().copied().collect();
        assert_eq!((claimed.len(), unique.len()), (30, 30), "a shard was claimed twice");
    }
}
