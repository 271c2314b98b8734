//! Client commands: they talk to a running service over gRPC, exactly as any other client would.

use std::{path::PathBuf, time::Duration};

use anyhow::{bail, Context};
use clap::Args;
use futures::StreamExt;
use indicatif::{ProgressBar, ProgressStyle};
use ope_proto::v1::{
    self as pb, dataset_service_client::DatasetServiceClient, evaluation_service_client::EvaluationServiceClient,
    training_service_client::TrainingServiceClient,
};
use tonic::transport::Channel;

use crate::policy_file;

/// Bytes per upload message; well under the default message limit.
const UPLOAD_CHUNK: usize = 1 << 20;

#[derive(Args)]
pub struct ServerArg {
    /// Address of the service.
    #[arg(long, env = "OPE_SERVER", default_value = "http://127.0.0.1:50051")]
    pub server: String,
}

impl ServerArg {
    pub async fn connect(&self) -> anyhow::Result<Channel> {
        Channel::from_shared(self.server.clone())?.connect().await.with_context(|| format!("connecting to {}", self.server))
    }
}

#[derive(Args)]
pub struct GenerateArgs {
    /// Output MCAP file.
    #[arg(long, default_value = "linear-gaussian.mcap")]
    pub out: PathBuf,
    /// Logged episodes.
    #[arg(long, default_value_t = 200)]
    pub episodes: usize,
    /// Seed of the behaviour policy's noise and the system's noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Also write the demo's target policies as JSON files into this folder.
    #[arg(long)]
    pub policies: Option<PathBuf>,
}

#[derive(Args)]
pub struct UploadArgs {
    #[command(flatten)]
    pub server: ServerArg,
    /// MCAP file of ope.v1.Step messages.
    pub file: PathBuf,
    /// Dataset name (default: the MCAP metadata's name, else the file name).
    #[arg(long)]
    pub name: Option<String>,
    /// Dataset description.
    #[arg(long, default_value = "")]
    pub description: String,
}

#[derive(Args)]
pub struct TrainArgs {
    #[command(flatten)]
    pub server: ServerArg,
    /// Dataset id.
    #[arg(long)]
    pub dataset: i64,
    /// Model kind.
    #[arg(long, default_value = "gaussian")]
    pub kind: String,
    /// Optimiser steps (Gaussian) or DSM steps (CDSB); default: the kind's default.
    #[arg(long)]
    pub steps: Option<u32>,
    /// Hidden layer sizes, comma separated (Gaussian model).
    #[arg(long, value_delimiter = ',')]
    pub hidden: Vec<u32>,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Members of a bootstrap ensemble (intervals then include model uncertainty).
    #[arg(long, default_value_t = 1)]
    pub ensemble: u32,
    /// Follow the job until it ends.
    #[arg(long)]
    pub watch: bool,
}

#[derive(Args)]
pub struct WatchArgs {
    #[command(flatten)]
    pub server: ServerArg,
    /// Job id.
    pub job: i64,
}

#[derive(Args)]
pub struct EvaluateArgs {
    #[command(flatten)]
    pub server: ServerArg,
    /// Model id.
    #[arg(long)]
    pub model: i64,
    /// Policy JSON file (the shared data's linear format or an MlpPolicy).
    #[arg(long)]
    pub policy: PathBuf,
    /// Horizon H.
    #[arg(long, default_value_t = 200)]
    pub horizon: u32,
    /// Discount γ.
    #[arg(long, default_value_t = 1.0)]
    pub gamma: f64,
    /// Monte Carlo rollouts.
    #[arg(long, default_value_t = 1000)]
    pub rollouts: u32,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Confidence level of the interval.
    #[arg(long, default_value_t = 0.95)]
    pub level: f64,
}

pub fn generate(args: GenerateArgs) -> anyhow::Result<()> {
    let demo = ope_envs::LinearGaussian::demo();
    let dataset = crate::demo::generate_dataset(&demo, args.episodes, args.seed);
    let bytes = crate::demo::to_mcap(&dataset, "linear-gaussian")?;
    std::fs::write(&args.out, &bytes).with_context(|| format!("writing {}", args.out.display()))?;
    println!("wrote {} ({} steps, {} episodes, {} bytes)", args.out.display(), dataset.len(), dataset.episode_count(), bytes.len());
    if let Some(folder) = args.policies {
        std::fs::create_dir_all(&folder)?;
        for (name, policy, truth) in crate::demo::targets(&demo) {
            let path = folder.join(format!("{name}.json"));
            std::fs::write(&path, serde_json::to_string_pretty(&policy)?)?;
            println!("wrote {} (true value {truth:.4} at H = {}, γ = 1)", path.display(), crate::demo::HORIZON);
        }
    }
    Ok(())
}

/// Uploads MCAP bytes in chunks and returns the stored dataset.
pub async fn upload_bytes(channel: Channel, name: String, description: String, bytes: Vec<u8>) -> anyhow::Result<pb::Dataset> {
    let header = pb::UploadDatasetRequest {
        payload: Some(pb::upload_dataset_request::Payload::Header(pb::DatasetHeader {
            name,
            description,
            format: pb::DatasetFormat::Mcap as i32,
            metadata: Default::default(),
        })),
    };
    let chunks: Vec<pb::UploadDatasetRequest> = bytes
        .chunks(UPLOAD_CHUNK)
        .map(|c| pb::UploadDatasetRequest { payload: Some(pb::upload_dataset_request::Payload::McapChunk(c.to_vec())) })
        .collect();
    let stream = tokio_stream::iter(std::iter::once(header).chain(chunks));
    Ok(DatasetServiceClient::new(channel).upload_dataset(stream).await?.into_inner())
}

pub async fn upload(args: UploadArgs) -> anyhow::Result<()> {
    let bytes = std::fs::read(&args.file).with_context(|| format!("reading {}", args.file.display()))?;
    let name = args.name.unwrap_or_default();
    let dataset = upload_bytes(args.server.connect().await?, name, args.description, bytes).await?;
    print_dataset(&dataset);
    Ok(())
}

fn print_dataset(d: &pb::Dataset) {
    let s = d.statistics.clone().unwrap_or_default();
    println!(
        "dataset {} {:?}: {} steps, {} episodes ({} terminal, {} truncated), obs dim {}, action dim {}, behaviour log-probs: {}",
        d.id, d.name, s.steps, s.episodes, s.terminal_episodes, s.truncated_episodes, s.observation_dim, s.action_dim, s.has_behavior_log_probs
    );
}

fn kind(name: &str) -> anyhow::Result<pb::ModelKind> {
    Ok(match name {
        "gaussian" => pb::ModelKind::Gaussian,
        "cdsb" => pb::ModelKind::Cdsb,
        other => bail!("unknown model kind {other:?} (gaussian, cdsb)"),
    })
}

pub async fn train(args: TrainArgs) -> anyhow::Result<()> {
    let channel = args.server.connect().await?;
    let kind = kind(&args.kind)?;
    let hyperparameters = match kind {
        pb::ModelKind::Gaussian => Some(pb::create_training_job_request::Hyperparameters::Gaussian(pb::GaussianHyperparameters {
            hidden_sizes: args.hidden.clone(),
            steps: args.steps,
            ..Default::default()
        })),
        pb::ModelKind::Cdsb => Some(pb::create_training_job_request::Hyperparameters::Cdsb(pb::CdsbHyperparameters {
            dsm_steps: args.steps,
            ..Default::default()
        })),
        pb::ModelKind::Unspecified => None,
    };
    let job = TrainingServiceClient::new(channel.clone())
        .create_training_job(pb::CreateTrainingJobRequest {
            dataset_id: args.dataset,
            kind: kind as i32,
            hyperparameters,
            seed: args.seed,
            ensemble_size: Some(args.ensemble),
            ..Default::default()
        })
        .await?
        .into_inner();
    println!("job {} queued", job.id);
    if args.watch {
        let done = watch_job(channel, job.id).await?;
        report_job(&done)?;
    }
    Ok(())
}

/// Follows a job with a progress bar and returns its final state.
pub async fn watch_job(channel: Channel, job: i64) -> anyhow::Result<pb::Job> {
    let mut events = TrainingServiceClient::new(channel).watch_job(pb::WatchJobRequest { id: job }).await?.into_inner();
    let bar = ProgressBar::new(1);
    bar.set_style(ProgressStyle::with_template("{spinner} job {prefix} [{bar:30}] {pos}/{len} {msg}").expect("valid template").progress_chars("=> "));
    bar.set_prefix(job.to_string());
    bar.enable_steady_tick(Duration::from_millis(200));
    let mut last = None;
    while let Some(event) = events.next().await {
        let event = event?;
        let Some(j) = event.job else { continue };
        if let Some(p) = &j.progress {
            bar.set_length(p.total_steps.max(1));
            bar.set_position(p.step);
            let val = p.validation_loss.map(|v| format!(" val {v:.4}")).unwrap_or_default();
            bar.set_message(format!("{} loss {:.4}{val} eta {:.0}s", p.stage, p.train_loss, p.eta_seconds));
        }
        let done = event.r#final;
        last = Some(j);
        if done {
            break;
        }
    }
    bar.finish_and_clear();
    last.context("the watch stream ended without a final event")
}

fn report_job(job: &pb::Job) -> anyhow::Result<()> {
    match pb::JobState::try_from(job.state) {
        Ok(pb::JobState::Succeeded) => {
            println!("job {} succeeded: model {}", job.id, job.model_id.unwrap_or_default());
            Ok(())
        }
        Ok(state) => bail!("job {} ended {:?}: {}", job.id, state, job.error),
        Err(_) => bail!("job {} is in an unknown state {}", job.id, job.state),
    }
}

pub async fn watch(args: WatchArgs) -> anyhow::Result<()> {
    let job = watch_job(args.server.connect().await?, args.job).await?;
    report_job(&job)
}

/// Runs an evaluation with a progress bar and returns the final estimate and evaluation id.
pub async fn evaluate_request(channel: Channel, request: pb::EvaluatePolicyRequest, show_progress: bool) -> anyhow::Result<(pb::ValueEstimate, i64)> {
    let mut stream = EvaluationServiceClient::new(channel).evaluate_policy(request).await?.into_inner();
    let bar = if show_progress { ProgressBar::new(1) } else { ProgressBar::hidden() };
    bar.set_style(ProgressStyle::with_template("{spinner} rollouts [{bar:30}] {pos}/{len} {msg}").expect("valid template").progress_chars("=> "));
    while let Some(message) = stream.next().await {
        let message = message?;
        match message.event {
            Some(pb::evaluate_policy_response::Event::Progress(p)) => {
                bar.set_length(p.rollouts_total);
                bar.set_position(p.rollouts_done);
                bar.set_message(format!("{:.4} ± {:.4}", p.running_estimate, p.running_standard_error));
            }
            Some(pb::evaluate_policy_response::Event::Estimate(e)) => {
                bar.finish_and_clear();
                return Ok((e, message.evaluation_id));
            }
            None => {}
        }
    }
    bail!("the evaluation stream ended without an estimate")
}

pub async fn evaluate(args: EvaluateArgs) -> anyhow::Result<()> {
    let policy = policy_file::read(&args.policy)?;
    let request = pb::EvaluatePolicyRequest {
        model_id: args.model,
        policy: Some(ope_server::policy_message(&policy.name, &policy.policy)),
        horizon: args.horizon,
        gamma: args.gamma,
        rollouts: args.rollouts,
        seed: args.seed,
        confidence_level: args.level,
        ..Default::default()
    };
    let (e, id) = evaluate_request(args.server.connect().await?, request, true).await?;
    let i = e.interval.unwrap_or_default();
    println!(
        "evaluation {id}: {} = {:.4} ± {:.4} (s.e.), {:.0}% interval [{:.4}, {:.4}] (H = {}, γ = {}, {} rollouts, {}; per-step {:.5}); {:.2}s",
        policy.name, e.value, e.standard_error, i.level * 100.0, i.low, i.high, e.horizon, e.gamma, e.rollouts, e.estimator, e.normalized_value, e.wall_time_seconds
    );
    Ok(())
}

pub async fn datasets(args: ServerArg) -> anyhow::Result<()> {
    let mut client = DatasetServiceClient::new(args.connect().await?);
    let mut token = String::new();
    loop {
        let page = client.list_datasets(pb::ListDatasetsRequest { page_size: 100, page_token: token }).await?.into_inner();
        page.datasets.iter().for_each(print_dataset);
        if page.next_page_token.is_empty() {
            return Ok(());
        }
        token = page.next_page_token;
    }
}

pub async fn models(args: ServerArg) -> anyhow::Result<()> {
    let mut client = TrainingServiceClient::new(args.connect().await?);
    let mut token = String::new();
    loop {
        let page = client.list_models(pb::ListModelsRequest { page_size: 100, page_token: token, dataset_id: None }).await?.into_inner();
        for m in &page.models {
            println!("model {} {:?}: kind {:?}, dataset {}, job {}, dims {}/{}", m.id, m.name, pb::ModelKind::try_from(m.kind).unwrap_or_default(), m.dataset_id, m.job_id, m.observation_dim, m.action_dim);
        }
        if page.next_page_token.is_empty() {
            return Ok(());
        }
        token = page.next_page_token;
    }
}
