//! `ope.v1.TrainingService`: training jobs and the models they produce.

use std::{pin::Pin, time::Duration};

use futures::Stream;
use ope_models::{ModelConfig, ModelKind, TrainingSpec};
use ope_proto::v1::{self as pb, create_training_job_request::Hyperparameters, training_service_server::TrainingService};
use ope_store::{DatasetId, JobId, JobState, ModelId, NewJob};
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status};

use crate::{convert, ApiError, AppState};

/// The training service over the shared application state.
pub struct Training {
    pub(crate) state: AppState,
}

/// How often `WatchJob` looks at the job; the worker may be another process, so it polls the store.
const WATCH_POLL: Duration = Duration::from_millis(200);

fn check_range<T: PartialOrd + std::fmt::Display + Copy>(field: &str, v: T, lo: T, hi: T) -> Result<T, ApiError> {
    if v < lo || v > hi {
        Err(ApiError::invalid(field, format!("{v} is outside [{lo}, {hi}]")))
    } else {
        Ok(v)
    }
}

/// Resolves the typed hyperparameters of a request into a model config, with defaults filled in.
pub(crate) fn model_config(kind: ModelKind, hyper: Option<&Hyperparameters>) -> Result<ModelConfig, ApiError> {
    let mut config = ModelConfig::default_for(kind);
    match (&mut config, hyper) {
        (_, None) => {}
        (ModelConfig::Gaussian(c), Some(Hyperparameters::Gaussian(h))) => {
            if !h.hidden_sizes.is_empty() {
                c.hidden_sizes = h
                    .hidden_sizes
                    .iter()
                    .enumerate()
                    .map(|(i, &n)| check_range(&format!("gaussian.hidden_sizes[{i}]"), n, 1, 4096).map(|n| n as usize))
                    .collect::<Result<_, _>>()?;
            }
            if let Some(v) = h.steps {
                c.steps = check_range("gaussian.steps", v, 1, 10_000_000)? as u64;
            }
            if let Some(v) = h.batch_size {
                c.batch_size = check_range("gaussian.batch_size", v, 1, 65_536)? as usize;
            }
            if let Some(v) = h.learning_rate {
                c.learning_rate = check_range("gaussian.learning_rate", v, 1e-8, 1.0)?;
            }
            if let Some(v) = h.weight_decay {
                c.weight_decay = check_range("gaussian.weight_decay", v, 0.0, 1.0)?;
            }
            if let Some(v) = h.eval_every {
                c.eval_every = check_range("gaussian.eval_every", v, 1, 10_000_000)? as u64;
            }
            if let Some(v) = h.checkpoint_every {
                c.checkpoint_every = check_range("gaussian.checkpoint_every", v, 1, 10_000_000)? as u64;
            }
        }
        (ModelConfig::Cdsb(c), Some(Hyperparameters::Cdsb(h))) => {
            if let Some(v) = h.hidden_size {
                c.network.hidden = check_range("cdsb.hidden_size", v, 1, 4096)? as usize;
            }
            if let Some(v) = h.blocks {
                c.network.blocks = check_range("cdsb.blocks", v, 1, 64)? as usize;
            }
            if let Some(v) = h.dsm_steps {
                c.dsm.steps = check_range("cdsb.dsm_steps", v, 1, 10_000_000)? as u64;
            }
            if let Some(v) = h.bridge_stages {
                c.bridge.stages = check_range("cdsb.bridge_stages", v, 0, 1000)? as usize;
            }
            if let Some(v) = h.bridge_steps {
                c.bridge.steps_per_epoch = check_range("cdsb.bridge_steps", v, 1, 1_000_000)? as u64;
            }
            if let Some(v) = h.sampling_steps {
                c.steps = check_range("cdsb.sampling_steps", v, 1, 10_000)? as usize;
            }
            if let Some(v) = h.batch_size {
                c.optim.batch_size = check_range("cdsb.batch_size", v, 1, 65_536)? as usize;
            }
            if let Some(v) = h.learning_rate {
                c.dsm.lr = check_range("cdsb.learning_rate", v, 1e-8, 1.0)?;
            }
            if let Some(v) = h.head_steps {
                c.head_training.steps = check_range("cdsb.head_steps", v, 1, 10_000_000)? as u64;
            }
            if h.sigma_min.is_some() || h.sigma_max.is_some() {
                let ope_bridge::SdeConfig::Ve(ve) = &mut c.sde else {
                    return Err(ApiError::invalid("cdsb.sigma_max", "σ settings apply to the VE schedule only"));
                };
                if let Some(v) = h.sigma_min {
                    ve.sigma_min = check_range("cdsb.sigma_min", v, 1e-6, 1e3)?;
                }
                if let Some(v) = h.sigma_max {
                    ve.sigma_max = check_range("cdsb.sigma_max", v, 1e-3, 1e4)?;
                }
            }
        }
        (config, Some(_)) => {
            return Err(ApiError::invalid("hyperparameters", format!("the hyperparameters given do not belong to model kind {}", config.kind())));
        }
    }
    config.validate().map_err(|e| ApiError::invalid("hyperparameters", e))?;
    Ok(config)
}

fn kind_from_proto(kind: i32) -> Result<ModelKind, ApiError> {
    match pb::ModelKind::try_from(kind) {
        Ok(pb::ModelKind::Gaussian) => Ok(ModelKind::Gaussian),
        Ok(pb::ModelKind::Cdsb) => Ok(ModelKind::Cdsb),
        _ => Err(ApiError::invalid("kind", "must be a model kind such as MODEL_KIND_GAUSSIAN")),
    }
}

impl Training {
    async fn create(&self, r: pb::CreateTrainingJobRequest) -> Result<pb::Job, ApiError> {
        let kind = kind_from_proto(r.kind)?;
        let config = model_config(kind, r.hyperparameters.as_ref())?;
        let spec = TrainingSpec { config, ensemble_size: r.ensemble_size.unwrap_or(1) as usize };
        spec.validate().map_err(|e| ApiError::invalid("ensemble_size", e))?;
        let validation_fraction = r.validation_fraction.unwrap_or(0.1);
        if !(0.0..=0.5).contains(&validation_fraction) {
            return Err(ApiError::invalid("validation_fraction", format!("{validation_fraction} is outside [0, 0.5]")));
        }
        let record = self
            .state
            .store
            .create_job(NewJob {
                dataset_id: DatasetId(r.dataset_id),
                kind: kind.as_str().to_string(),
                config_json: spec.to_json(),
                seed: r.seed,
                validation_fraction,
                name: r.name,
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
    async fn create_training_job(&self, request: Request<pb::CreateTrainingJobRequest>) -> Result<Response<pb::Job>, Status> {
        Ok(Response::new(self.create(request.into_inner()).await?))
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
                tokio::time::sleep(WATCH_POLL).await;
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
        let record = self.state.store.cancel_job(JobId(request.into_inner().id)).await.map_err(ApiError::from)?;
        Ok(Response::new(convert::job(&record)))
    }

    async fn get_model(&self, request: Request<pb::GetModelRequest>) -> Result<Response<pb::Model>, Status> {
        let record = self.state.store.get_model(ModelId(request.into_inner().id)).await.map_err(ApiError::from)?;
        Ok(Response::new(convert::model(&record)))
    }

    async fn list_models(&self, request: Request<pb::ListModelsRequest>) -> Result<Response<pb::ListModelsResponse>, Status> {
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
