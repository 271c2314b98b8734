//! [`Client`]: the calls the commands, the benchmark and the tests make.

use std::future::Future;

use futures::StreamExt;
use ope_proto::v1::{
    self as pb, dataset_service_client::DatasetServiceClient, evaluation_service_client::EvaluationServiceClient,
    training_service_client::TrainingServiceClient, upload_dataset_request::Payload,
};
use tonic::{
    metadata::{Ascii, MetadataValue},
    service::{interceptor::InterceptedService, Interceptor},
    transport::{Channel, ClientTlsConfig},
};

use crate::ClientError;

/// Bytes per MCAP upload message; well under the service's default message limit (64 MiB).
const UPLOAD_CHUNK: usize = 1 << 20;
/// Steps per `StepBatch` message: a few MiB even for large observations.
const UPLOAD_STEPS: usize = 10_000;

/// Items per page when listing everything.
const PAGE_SIZE: u32 = 100;

/// Follows page tokens from the first page to the last; `page` fetches the page of a token and
/// returns its items with the next token (empty after the last page).
async fn all_pages<T, F, Fut>(mut page: F) -> Result<Vec<T>, ClientError>
where
    F: FnMut(String) -> Fut,
    Fut: Future<Output = Result<(Vec<T>, String), ClientError>>,
{
    let (mut all, mut token) = (Vec::new(), String::new());
    loop {
        let (items, next) = page(token).await?;
        all.extend(items);
        if next.is_empty() {
            return Ok(all);
        }
        token = next;
    }
}

/// How a client connects and who it calls as.
#[derive(Clone, Default)]
pub struct ConnectOptions {
    /// Sent as `authorization: Bearer <token>` with every call; needed when the service
    /// checks tokens.
    pub token: Option<String>,
    /// TLS settings for an `https://` URL (made by [`crate::tls::client_config`]: the CA to
    /// trust, a client certificate); `None` with `https://` trusts the system's roots.
    pub tls: Option<ClientTlsConfig>,
}

impl std::fmt::Debug for ConnectOptions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ConnectOptions")
            .field("token", &self.token.as_ref().map(|_| "<hidden>"))
            .field("tls", &self.tls.is_some())
            .finish()
    }
}

/// The interceptor that adds the bearer token, if any, to every call.
#[derive(Clone)]
pub struct Credentials {
    authorization: Option<MetadataValue<Ascii>>,
}

impl std::fmt::Debug for Credentials {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(if self.authorization.is_some() { "Credentials(bearer token)" } else { "Credentials(none)" })
    }
}

impl Interceptor for Credentials {
    fn call(&mut self, mut request: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(value) = &self.authorization {
            request.metadata_mut().insert("authorization", value.clone());
        }
        Ok(request)
    }
}

/// The channel with the client's credentials: what the generated stubs of [`Client`] call through.
pub type Transport = InterceptedService<Channel, Credentials>;

/// A connection to the service; cheap to clone (the channel multiplexes calls).
#[derive(Debug, Clone)]
pub struct Client {
    channel: Channel,
    credentials: Credentials,
}

/// A training job that succeeded, with its model.
#[derive(Debug, Clone)]
pub struct Trained {
    /// The job's final state.
    pub job: pb::Job,
    /// The model it produced.
    pub model: pb::Model,
}

/// The end of an evaluation.
#[derive(Debug, Clone)]
pub struct Evaluated {
    /// The final estimate.
    pub estimate: pb::ValueEstimate,
    /// The id under which the service stored the evaluation.
    pub evaluation_id: i64,
}

/// The end of a policy set's evaluation.
#[derive(Debug, Clone)]
pub struct EvaluatedSet {
    /// The ranking.
    pub set: pb::PolicySetEstimate,
    /// The id under which the service stored the evaluation.
    pub evaluation_id: i64,
}

/// How a watched evaluation ended: one policy's estimate or a policy set's ranking.
#[derive(Debug, Clone)]
pub enum Watched {
    /// An `EvaluatePolicy` or `EvaluateRemotePolicy` evaluation.
    Policy(Box<Evaluated>),
    /// An `EvaluatePolicySet` evaluation.
    PolicySet(EvaluatedSet),
}

/// Reads the messages of one evaluation (of `method`) to its answer.
async fn read_answer(
    mut stream: tonic::Streaming<pb::EvaluatePolicyResponse>,
    method: &'static str,
    mut on_progress: impl FnMut(&pb::EvaluationProgress),
) -> Result<Watched, ClientError> {
    while let Some(message) = stream.next().await {
        let message = message.map_err(ClientError::rpc(method))?;
        let evaluation_id = message.evaluation_id;
        match message.event {
            Some(pb::evaluate_policy_response::Event::Progress(p)) => on_progress(&p),
            Some(pb::evaluate_policy_response::Event::Estimate(estimate)) => {
                return Ok(Watched::Policy(Box::new(Evaluated { estimate, evaluation_id })));
            }
            Some(pb::evaluate_policy_response::Event::PolicySet(set)) => {
                return Ok(Watched::PolicySet(EvaluatedSet { set, evaluation_id }));
            }
            None => {}
        }
    }
    Err(ClientError::Protocol("the evaluation stream ended without an estimate".into()))
}

/// Reads the messages of one policy's evaluation (of `method`) to its estimate.
async fn read_evaluation(
    stream: tonic::Streaming<pb::EvaluatePolicyResponse>,
    method: &'static str,
    on_progress: impl FnMut(&pb::EvaluationProgress),
) -> Result<Evaluated, ClientError> {
    match read_answer(stream, method, on_progress).await? {
        Watched::Policy(evaluated) => Ok(*evaluated),
        Watched::PolicySet(set) => Err(ClientError::Protocol(format!(
            "evaluation {} is a policy set, not one policy's estimate",
            set.evaluation_id
        ))),
    }
}

/// The model of a finished job, or why there is none.
pub fn model_of(job: &pb::Job) -> Result<i64, ClientError> {
    match job.model_id.filter(|_| job.state == pb::JobState::Succeeded as i32) {
        Some(model) => Ok(model),
        None => Err(ClientError::JobEnded {
            job: job.id,
            kind: pb::ModelKind::try_from(job.kind).map(|k| k.as_str_name().to_string()).unwrap_or_default(),
            state: pb::JobState::try_from(job.state)
                .map(|s| s.as_str_name().to_string())
                .unwrap_or_else(|_| job.state.to_string()),
            message: job.error.clone(),
        }),
    }
}

impl Client {
    /// Connects to the service at `url` (`http://HOST:PORT`, or `https://HOST:PORT` trusting
    /// the system's roots) without credentials.
    pub async fn connect(url: &str) -> Result<Client, ClientError> {
        Client::connect_with(url, &ConnectOptions::default()).await
    }

    /// Connects to the service at `url` with `options`.
    pub async fn connect_with(url: &str, options: &ConnectOptions) -> Result<Client, ClientError> {
        let authorization = match &options.token {
            Some(token) => Some(format!("Bearer {token}").parse().map_err(|_| ClientError::InvalidToken)?),
            None => None,
        };
        let mut endpoint = Channel::from_shared(url.to_string())
            .map_err(|e| ClientError::Url { url: url.to_string(), message: e.to_string() })?;
        let https = endpoint.uri().scheme_str() == Some("https");
        let tls = match (&options.tls, https) {
            (Some(tls), true) => Some(tls.clone()),
            (None, true) => Some(ClientTlsConfig::new().with_native_roots()),
            // tonic would quietly connect in plain text.
            (Some(_), false) => return Err(ClientError::TlsNeedsHttps { url: url.to_string() }),
            (None, false) => None,
        };
        if let Some(tls) = tls {
            endpoint =
                endpoint.tls_config(tls).map_err(|source| ClientError::Connect { url: url.to_string(), source })?;
        }
        let channel =
            endpoint.connect().await.map_err(|source| ClientError::Connect { url: url.to_string(), source })?;
        Ok(Client { channel, credentials: Credentials { authorization } })
    }

    /// The channel without credentials, for services this client does not wrap (health, and
    /// reflection unless the service protects it; see [`Client::transport`]).
    pub fn channel(&self) -> &Channel {
        &self.channel
    }

    /// The channel with this client's credentials, for stubs this client does not wrap.
    pub fn transport(&self) -> Transport {
        InterceptedService::new(self.channel.clone(), self.credentials.clone())
    }

    /// The generated stub of `DatasetService`, for calls this client does not wrap.
    pub fn datasets(&self) -> DatasetServiceClient<Transport> {
        DatasetServiceClient::new(self.transport())
    }

    /// The generated stub of `TrainingService`.
    pub fn training(&self) -> TrainingServiceClient<Transport> {
        TrainingServiceClient::new(self.transport())
    }

    /// The generated stub of `EvaluationService`.
    pub fn evaluation(&self) -> EvaluationServiceClient<Transport> {
        EvaluationServiceClient::new(self.transport())
    }

    /// Uploads an MCAP file in chunks. An empty `name` takes the file's metadata name.
    pub async fn upload_mcap(&self, name: &str, description: &str, bytes: &[u8]) -> Result<pb::Dataset, ClientError> {
        let chunks = bytes.chunks(UPLOAD_CHUNK).map(|c| Payload::McapChunk(c.to_vec()));
        self.upload(pb::DatasetFormat::Mcap, name, description, None, chunks.collect()).await
    }

    /// Uploads an NPZ file of the D4RL/Minari transition arrays (`DATASET_FORMAT_NPZ`), in chunks.
    pub async fn upload_npz(&self, name: &str, description: &str, bytes: &[u8]) -> Result<pb::Dataset, ClientError> {
        let chunks = bytes.chunks(UPLOAD_CHUNK).map(|c| Payload::NpzChunk(c.to_vec()));
        self.upload(pb::DatasetFormat::Npz, name, description, None, chunks.collect()).await
    }

    /// Uploads an HDF5 file of the same arrays, as D4RL stores them (see [`ope_ingest::read_hdf5`]).
    pub async fn upload_hdf5(&self, name: &str, description: &str, bytes: &[u8]) -> Result<pb::Dataset, ClientError> {
        let chunks = bytes.chunks(UPLOAD_CHUNK).map(|c| Payload::Hdf5Chunk(c.to_vec()));
        self.upload(pb::DatasetFormat::Hdf5, name, description, None, chunks.collect()).await
    }

    /// Uploads logged steps as `Step` messages, in batches.
    pub async fn upload_steps(
        &self,
        name: &str,
        description: &str,
        steps: Vec<pb::Step>,
    ) -> Result<pb::Dataset, ClientError> {
        // The count lets the service refuse a stream that ends early instead of storing a part.
        let expected = Some(steps.len() as u64);
        let batches = steps.chunks(UPLOAD_STEPS).map(|c| Payload::Steps(pb::StepBatch { steps: c.to_vec() }));
        self.upload(pb::DatasetFormat::Steps, name, description, expected, batches.collect()).await
    }

    async fn upload(
        &self,
        format: pb::DatasetFormat,
        name: &str,
        description: &str,
        expected_steps: Option<u64>,
        body: Vec<Payload>,
    ) -> Result<pb::Dataset, ClientError> {
        let header = Payload::Header(pb::DatasetHeader {
            name: name.to_string(),
            description: description.to_string(),
            format: format as i32,
            expected_steps,
            ..Default::default()
        });
        let messages = std::iter::once(header).chain(body).map(|p| pb::UploadDatasetRequest { payload: Some(p) });
        let response = self.datasets().upload_dataset(tokio_stream::iter(messages)).await;
        Ok(response.map_err(ClientError::rpc("UploadDataset"))?.into_inner())
    }

    /// Every dataset, all pages.
    pub async fn list_datasets(&self) -> Result<Vec<pb::Dataset>, ClientError> {
        all_pages(|page_token| async move {
            let request = pb::ListDatasetsRequest { page_size: PAGE_SIZE, page_token };
            let page = self.datasets().list_datasets(request).await.map_err(ClientError::rpc("ListDatasets"))?;
            let page = page.into_inner();
            Ok((page.datasets, page.next_page_token))
        })
        .await
    }

    /// One dataset.
    pub async fn get_dataset(&self, id: i64) -> Result<pb::Dataset, ClientError> {
        let call = self.datasets().get_dataset(pb::GetDatasetRequest { id }).await;
        Ok(call.map_err(ClientError::rpc("GetDataset"))?.into_inner())
    }

    /// Deletes a dataset; with `force` also the jobs, models and evaluations built on it.
    pub async fn delete_dataset(&self, id: i64, force: bool) -> Result<(), ClientError> {
        let call = self.datasets().delete_dataset(pb::DeleteDatasetRequest { id, force }).await;
        call.map_err(ClientError::rpc("DeleteDataset"))?;
        Ok(())
    }

    /// One model.
    pub async fn get_model(&self, id: i64) -> Result<pb::Model, ClientError> {
        let call = self.training().get_model(pb::GetModelRequest { id }).await;
        Ok(call.map_err(ClientError::rpc("GetModel"))?.into_inner())
    }

    /// Every training job, all pages.
    pub async fn list_jobs(&self) -> Result<Vec<pb::Job>, ClientError> {
        all_pages(|page_token| async move {
            let request = pb::ListJobsRequest { page_size: PAGE_SIZE, page_token, dataset_id: None };
            let page = self.training().list_jobs(request).await.map_err(ClientError::rpc("ListJobs"))?;
            let page = page.into_inner();
            Ok((page.jobs, page.next_page_token))
        })
        .await
    }

    /// One training job.
    pub async fn get_job(&self, id: i64) -> Result<pb::Job, ClientError> {
        let call = self.training().get_job(pb::GetJobRequest { id }).await;
        Ok(call.map_err(ClientError::rpc("GetJob"))?.into_inner())
    }

    /// Asks the service to stop a queued or running job; returns the job as it is then.
    pub async fn cancel_job(&self, id: i64) -> Result<pb::Job, ClientError> {
        let call = self.training().cancel_job(pb::CancelJobRequest { id }).await;
        Ok(call.map_err(ClientError::rpc("CancelJob"))?.into_inner())
    }

    /// Every model, all pages.
    pub async fn list_models(&self) -> Result<Vec<pb::Model>, ClientError> {
        all_pages(|page_token| async move {
            let request = pb::ListModelsRequest { page_size: PAGE_SIZE, page_token, dataset_id: None };
            let page = self.training().list_models(request).await.map_err(ClientError::rpc("ListModels"))?;
            let page = page.into_inner();
            Ok((page.models, page.next_page_token))
        })
        .await
    }

    /// Queues a training job.
    pub async fn create_training_job(&self, request: pb::CreateTrainingJobRequest) -> Result<pb::Job, ClientError> {
        let job = self.training().create_training_job(request).await.map_err(ClientError::rpc("CreateTrainingJob"))?;
        Ok(job.into_inner())
    }

    /// Follows a job through `WatchJob` until its final state, which it returns; `on_update`
    /// sees every state the service reports, the final one included.
    pub async fn watch_job(&self, id: i64, mut on_update: impl FnMut(&pb::Job)) -> Result<pb::Job, ClientError> {
        let watch = self.training().watch_job(pb::WatchJobRequest { id }).await;
        let mut events = watch.map_err(ClientError::rpc("WatchJob"))?.into_inner();
        while let Some(event) = events.next().await {
            let event = event.map_err(ClientError::rpc("WatchJob"))?;
            let Some(job) = event.job else { continue };
            on_update(&job);
            if event.r#final {
                return Ok(job);
            }
        }
        Err(ClientError::Protocol(format!("the watch stream of job {id} ended without a final event")))
    }

    /// Queues a training job, follows it to its end and fetches its model; a job that ends
    /// without a model is a [`ClientError::JobEnded`].
    pub async fn train(
        &self,
        request: pb::CreateTrainingJobRequest,
        on_update: impl FnMut(&pb::Job),
    ) -> Result<Trained, ClientError> {
        let queued = self.create_training_job(request).await?;
        let job = self.watch_job(queued.id, on_update).await?;
        let id = model_of(&job)?;
        let model =
            self.training().get_model(pb::GetModelRequest { id }).await.map_err(ClientError::rpc("GetModel"))?;
        Ok(Trained { job, model: model.into_inner() })
    }

    /// Runs `EvaluatePolicy` to its end; `on_progress` sees each progress report. The evaluation
    /// is stored when it starts and runs on if this call is dropped: follow it again with
    /// [`Client::watch_evaluation`].
    pub async fn evaluate(
        &self,
        request: pb::EvaluatePolicyRequest,
        on_progress: impl FnMut(&pb::EvaluationProgress),
    ) -> Result<Evaluated, ClientError> {
        let call = self.evaluation().evaluate_policy(request).await;
        let stream = call.map_err(ClientError::rpc("EvaluatePolicy"))?.into_inner();
        read_evaluation(stream, "EvaluatePolicy", on_progress).await
    }

    /// Follows a stored evaluation through `WatchEvaluation` to its estimate (at once for a
    /// finished one); a failed or cancelled one is the status it ended with.
    pub async fn watch_evaluation(
        &self,
        id: i64,
        on_progress: impl FnMut(&pb::EvaluationProgress),
    ) -> Result<Watched, ClientError> {
        let call = self.evaluation().watch_evaluation(pb::WatchEvaluationRequest { id }).await;
        let stream = call.map_err(ClientError::rpc("WatchEvaluation"))?.into_inner();
        read_answer(stream, "WatchEvaluation", on_progress).await
    }

    /// Asks the service to stop a running evaluation; returns it as it was when asked.
    pub async fn cancel_evaluation(&self, id: i64) -> Result<pb::Evaluation, ClientError> {
        let call = self.evaluation().cancel_evaluation(pb::CancelEvaluationRequest { id }).await;
        Ok(call.map_err(ClientError::rpc("CancelEvaluation"))?.into_inner())
    }

    /// One stored evaluation.
    pub async fn get_evaluation(&self, id: i64) -> Result<pb::Evaluation, ClientError> {
        let call = self.evaluation().get_evaluation(pb::GetEvaluationRequest { id }).await;
        Ok(call.map_err(ClientError::rpc("GetEvaluation"))?.into_inner())
    }

    /// Every stored evaluation, in id order.
    pub async fn list_evaluations(&self) -> Result<Vec<pb::Evaluation>, ClientError> {
        all_pages(|page_token| async move {
            let request = pb::ListEvaluationsRequest { page_size: PAGE_SIZE, page_token, ..Default::default() };
            let page =
                self.evaluation().list_evaluations(request).await.map_err(ClientError::rpc("ListEvaluations"))?;
            let page = page.into_inner();
            Ok((page.evaluations, page.next_page_token))
        })
        .await
    }

    /// Runs `EvaluatePolicySet` to its end and returns the ranking with the evaluation's id;
    /// `on_progress` sees each progress report.
    pub async fn evaluate_policy_set(
        &self,
        request: pb::EvaluatePolicySetRequest,
        mut on_progress: impl FnMut(&pb::EvaluationProgress),
    ) -> Result<EvaluatedSet, ClientError> {
        let call = self.evaluation().evaluate_policy_set(request).await;
        let mut stream = call.map_err(ClientError::rpc("EvaluatePolicySet"))?.into_inner();
        while let Some(message) = stream.next().await {
            let message = message.map_err(ClientError::rpc("EvaluatePolicySet"))?;
            match message.event {
                Some(pb::evaluate_policy_set_response::Event::Progress(p)) => on_progress(&p),
                Some(pb::evaluate_policy_set_response::Event::Estimate(set)) => {
                    return Ok(EvaluatedSet { set, evaluation_id: message.evaluation_id })
                }
                None => {}
            }
        }
        Err(ClientError::Protocol("the policy-set stream ended without an estimate".into()))
    }
}
