//! The three calls the harness makes, through the generated gRPC clients as any user would.

use std::time::Instant;

use futures::StreamExt;
use ope_proto::v1::{
    self as pb, dataset_service_client::DatasetServiceClient, evaluation_service_client::EvaluationServiceClient,
    training_service_client::TrainingServiceClient,
};
use tonic::transport::Channel;

use crate::BenchError;

/// Bytes per upload message; well under the default message limit.
const UPLOAD_CHUNK: usize = 1 << 20;

/// Uploads MCAP bytes as a dataset; returns it with the upload wall time in seconds.
pub async fn upload(channel: Channel, name: &str, bytes: Vec<u8>) -> Result<(pb::Dataset, f64), BenchError> {
    let started = Instant::now();
    let header = pb::UploadDatasetRequest {
        payload: Some(pb::upload_dataset_request::Payload::Header(pb::DatasetHeader {
            name: name.to_string(),
            description: "uploaded by bench-ope".into(),
            format: pb::DatasetFormat::Mcap as i32,
            metadata: Default::default(),
        })),
    };
    let chunks: Vec<pb::UploadDatasetRequest> = bytes
        .chunks(UPLOAD_CHUNK)
        .map(|c| pb::UploadDatasetRequest {
            payload: Some(pb::upload_dataset_request::Payload::McapChunk(c.to_vec())),
        })
        .collect();
    let stream = tokio_stream::iter(std::iter::once(header).chain(chunks));
    let dataset = DatasetServiceClient::new(channel)
        .upload_dataset(stream)
        .await
        .map_err(BenchError::rpc("UploadDataset"))?
        .into_inner();
    Ok((dataset, started.elapsed().as_secs_f64()))
}

/// A finished training job with its model.
pub struct Trained {
    /// The job's final state.
    pub job: pb::Job,
    /// The model it produced.
    pub model: pb::Model,
    /// Wall time from job creation to the final event, in seconds.
    pub wall_s: f64,
}

/// Queues a training job, follows it through `WatchJob` to its end and fetches the model.
/// `on_progress` sees each progress report.
pub async fn train(
    channel: Channel,
    request: pb::CreateTrainingJobRequest,
    on_progress: &mut dyn FnMut(&pb::JobProgress),
) -> Result<Trained, BenchError> {
    let started = Instant::now();
    let mut training = TrainingServiceClient::new(channel);
    let kind = pb::ModelKind::try_from(request.kind)
        .map(|k| k.as_str_name().to_string())
        .unwrap_or_default();
    let job = training
        .create_training_job(request)
        .await
        .map_err(BenchError::rpc("CreateTrainingJob"))?
        .into_inner();
    let mut events = training
        .watch_job(pb::WatchJobRequest { id: job.id })
        .await
        .map_err(BenchError::rpc("WatchJob"))?
        .into_inner();
    let mut last = None;
    while let Some(event) = events.next().await {
        let event = event.map_err(BenchError::rpc("WatchJob"))?;
        if let Some(p) = event.job.as_ref().and_then(|j| j.progress.as_ref()) {
            on_progress(p);
        }
        let done = event.r#final;
        last = event.job.or(last);
        if done {
            break;
        }
    }
    let wall_s = started.elapsed().as_secs_f64();
    let job = last.ok_or_else(|| {
        BenchError::Protocol(format!(
            "the watch stream of job {} ended without a final event",
            job.id
        ))
    })?;
    let Some(model_id) = job.model_id.filter(|_| job.state == pb::JobState::Succeeded as i32) else {
        let state = pb::JobState::try_from(job.state)
            .map(|s| s.as_str_name().to_string())
            .unwrap_or_else(|_| job.state.to_string());
        return Err(BenchError::Job {
            job: job.id,
            kind,
            state,
            message: job.error.clone(),
        });
    };
    let model = training
        .get_model(pb::GetModelRequest { id: model_id })
        .await
        .map_err(BenchError::rpc("GetModel"))?
        .into_inner();
    Ok(Trained { job, model, wall_s })
}

/// Runs `EvaluatePolicy` to its end; returns the final estimate and the call's wall time in seconds.
pub async fn evaluate(
    channel: Channel,
    request: pb::EvaluatePolicyRequest,
) -> Result<(pb::ValueEstimate, f64), BenchError> {
    let started = Instant::now();
    let mut stream = EvaluationServiceClient::new(channel)
        .evaluate_policy(request)
        .await
        .map_err(BenchError::rpc("EvaluatePolicy"))?
        .into_inner();
    while let Some(message) = stream.next().await {
        if let Some(pb::evaluate_policy_response::Event::Estimate(e)) =
            message.map_err(BenchError::rpc("EvaluatePolicy"))?.event
        {
            return Ok((e, started.elapsed().as_secs_f64()));
        }
    }
    Err(BenchError::Protocol(
        "the evaluation stream ended without an estimate".into(),
    ))
}
