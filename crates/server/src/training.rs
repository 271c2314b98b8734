//! `ope.v1.TrainingService`: training jobs and the models they produce.

use std::{pin::Pin, time::Duration};

use futures::Stream;
use ope_core::ModelError;
use ope_proto::v1::{self as pb, training_service_server::TrainingService};
use ope_registry::{Kind, TrainingSpec};
use ope_store::{DatasetId, JobId, JobState, ModelId, NewJob, RequestKey};
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status};

use crate::{auth, convert, ApiError, AppState};

/// The training service over the shared application state.
pub struct Training {
    pub(crate) state: AppState,
}

/// How often `WatchJob` looks at the job; the worker may be another process, so it polls the store.
const WATCH_POLL: Duration = Duration::from_millis(200);

/// The model kind a request names.
fn kind_from_proto(kind: i32) -> Result<Kind, ApiError> {
    Kind::from_proto(kind).ok_or_else(|| {
        let names: Vec<String> = Kind::all().map(|k| k.proto().as_str_name().to_string()).collect();
        ApiError::invalid("kind", format!("must be one of {}", names.join(", ")))
    })
}

impl Training {
    async fn create(&self, r: pb::CreateTrainingJobRequest, created_by: Option<String>) -> Result<pb::Job, ApiError> {
        let kind = kind_from_proto(r.kind)?;
        let ensemble_size = r.ensemble_size.map_or(kind.default_ensemble_size(), |k| k as usize);
        // The kind's validation names the field (e.g. `cdsb.hidden_size`) in its message.
        let spec =
            TrainingSpec::from_request(kind, r.hyperparameters.as_ref(), ensemble_size).map_err(|e| match e {
                e @ ModelError::InvalidConfig(_) => ApiError::Model(e),
                e => ApiError::invalid("hyperparameters", e),
            })?;
        let request = convert::request_id("request_id", &r.request_id)?
            .map(|request_id| RequestKey { request_id, digest: convert::training_request_digest(&r) });
        let validation_fraction = r.validation_fraction.unwrap_or(0.1);
        if !(0.0..=0.5).contains(&validation_fraction) {
            return Err(ApiError::invalid("validation_fraction", format!("{validation_fraction} is outside [0, 0.5]")));
        }
        let record = self
            .state
            .store
            .create_job(NewJob {
                dataset_id: DatasetId(r.dataset_id),
                kind: kind.name().to_string(),
                config_json: spec.to_json(),
                seed: r.seed,
                validation_fraction,
                name: r.name,
                created_by,
                request,
            })
            .await?;
        tracing::info!(job = %record.id, dataset = r.dataset_id, %kind, "job queued");
        Ok(convert::job(&record))
    }
}

type JobEvents = Pin<Box<dyn Stream<Item = Result<pb::JobEvent, Status>> + Send>>;

fn is_final(state: JobState) -> bool {
    matches!(state, JobState::Succeeded | JobState::Failed | JobState::Cancelled)
}

#[tonic::async_trait]
impl TrainingService for Training {
    async fn create_training_job(
        &self,
        request: Request<pb::CreateTrainingJobRequest>,
    ) -> Result<Response<pb::Job>, Status> {
        let created_by = auth::caller(&request).map(|p| p.name);
        Ok(Response::new(self.create(request.into_inner(), created_by).await?))
    }

    async fn get_job(&self, request: Request<pb::GetJobRequest>) -> Result<Response<pb::Job>, Status> {
        let record = self.state.store.get_job(JobId(request.into_inner().id)).await.map_err(ApiError::from)?;
        Ok(Response::new(convert::job(&record)))
    }

    async fn list_jobs(&self, request: Request<pb::ListJobsRequest>) -> Result<Response<pb::ListJobsResponse>, Status> {
        let r = request.into_inner();
        let after = convert::page_token(&r.page_token)?.map(JobId);
        let (records, next) = self
            .state
            .store
            .list_jobs(convert::page_size(r.page_size), after, r.dataset_id.map(DatasetId))
            .await
            .map_err(ApiError::from)?;
        Ok(Response::new(pb::ListJobsResponse {
            jobs: records.iter().map(convert::job).collect(),
            next_page_token: next.map(|id| id.0.to_string()).unwrap_or_default(),
        }))
    }

    type WatchJobStream = JobEvents;

    async fn watch_job(&self, request: Request<pb::WatchJobRequest>) -> Result<Response<Self::WatchJobStream>, Status> {
        let id = JobId(request.into_inner().id);
        let store = self.state.store.clone();
        // Fail fast on an unknown job, before the stream starts.
        let first = store.get_job(id).await.map_err(ApiError::from)?;
        let (tx, rx) = tokio::sync::mpsc::channel(16);
        tokio::spawn(async move {
            let mut last: Option<(i64, Option<String>, JobState)> = None;
            let mut record = first;
            loop {
                let key = (record.updated_at, record.progress_json.clone(), record.state);
                let done = is_final(record.state);
                if last.as_ref() != Some(&key) {
                    let event = pb::JobEvent { job: Some(convert::job(&record)), r#final: done };
                    if tx.send(Ok(event)).await.is_err() {
                        return; // the client went away
                    }
                    last = Some(key);
                }
                if done {
                    return;
                }
                // A client that went away ends the poll now: a job that does not change (queued
                // behind another, or in a long stage) would otherwise keep it alive.
                tokio::select! {
                    _ = tx.closed() => return,
                    _ = tokio::time::sleep(WATCH_POLL) => {}
                }
                record = match store.get_job(id).await {
                    Ok(r) => r,
                    Err(e) => {
                        let _ = tx.send(Err(ApiError::from(e).into())).await;
                        return;
                    }
                };
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn cancel_job(&self, request: Request<pb::CancelJobRequest>) -> Result<Response<pb::Job>, Status> {
        let only_own = auth::only_own(&request);
        let id = JobId(request.into_inner().id);
        let record = self.state.store.cancel_job(id, only_own.as_deref()).await.map_err(ApiError::from)?;
        Ok(Response::new(convert::job(&record)))
    }

    async fn get_model(&self, request: Request<pb::GetModelRequest>) -> Result<Response<pb::Model>, Status> {
        let record = self.state.store.get_model(ModelId(request.into_inner().id)).await.map_err(ApiError::from)?;
        Ok(Response::new(convert::model(&record)))
    }

    async fn list_models(
        &self,
        request: Request<pb::ListModelsRequest>,
    ) -> Result<Response<pb::ListModelsResponse>, Status> {
        let r = request.into_inner();
        let after = convert::page_token(&r.page_token)?.map(ModelId);
        let (records, next) = self
            .state
            .store
            .list_models(convert::page_size(r.page_size), after, r.dataset_id.map(DatasetId))
            .await
            .map_err(ApiError::from)?;
        Ok(Response::new(pb::ListModelsResponse {
            models: records.iter().map(convert::model).collect(),
            next_page_token: next.map(|id| id.0.to_string()).unwrap_or_default(),
        }))
    }
}
