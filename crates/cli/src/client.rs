//! Client commands: they talk to a running service over gRPC through `ope-client`, exactly as
//! any other client would.

use std::{collections::BTreeMap, path::PathBuf, time::Duration};

use anyhow::{bail, Context};
use clap::{Args, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use ope_client::{
    tls::{ClientTlsFiles, IdentityFiles},
    Client, ConnectOptions,
};
use ope_proto::v1 as pb;
use serde::Serialize;

use crate::output::Output;

#[derive(Args)]
pub struct ServerArg {
    /// Address of the service; https://HOST:PORT for a service with TLS.
    #[arg(long, env = "OPE_SERVER", default_value = "http://127.0.0.1:50051")]
    pub server: String,
    /// TLS: trust only this CA (PEM) for the server's certificate; without it an https:// URL
    /// trusts the system's roots.
    #[arg(long, env = "OPE_TLS_CA")]
    pub tls_ca: Option<PathBuf>,
    /// Mutual TLS: this client's certificate (PEM), for a server that requires one.
    #[arg(long, env = "OPE_CLIENT_TLS_CERT", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// Mutual TLS: the private key of --tls-cert (PEM).
    #[arg(long, env = "OPE_CLIENT_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// TLS: the name the server's certificate must carry, when it is not the URL's host.
    #[arg(long, env = "OPE_TLS_DOMAIN")]
    pub tls_domain: Option<String>,
    /// Bearer token, for a service that checks tokens (better given as OPE_TOKEN than on the
    /// command line, where other users of the machine can see it).
    #[arg(long, env = "OPE_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
}

impl ServerArg {
    pub async fn connect(&self) -> anyhow::Result<Client> {
        let identity = match (&self.tls_cert, &self.tls_key) {
            (Some(cert), Some(key)) => Some(IdentityFiles { cert: cert.clone(), key: key.clone() }),
            _ => None,
        };
        let any_tls = self.tls_ca.is_some() || identity.is_some() || self.tls_domain.is_some();
        let tls = if any_tls {
            let files = ClientTlsFiles { ca: self.tls_ca.clone(), identity, domain: self.tls_domain.clone() };
            Some(ope_client::tls::client_config(&files)?)
        } else {
            None
        };
        let options = ConnectOptions { token: self.token.clone(), tls };
        Ok(Client::connect_with(&self.server, &options).await?)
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
pub struct ConvertArgs {
    /// NPZ or HDF5 (D4RL) file of the D4RL/Minari transition arrays: observations, actions,
    /// rewards, next_observations, terminals, and optionally timeouts and behavior_log_probs (or
    /// infos/action_log_probs).
    pub file: PathBuf,
    /// Output MCAP file.
    #[arg(long)]
    pub out: PathBuf,
    /// Dataset name stored in the MCAP metadata (default: the input file's stem).
    #[arg(long)]
    pub name: Option<String>,
}

#[derive(Args)]
pub struct UploadArgs {
    #[command(flatten)]
    pub server: ServerArg,
    /// MCAP file of ope.v1.Step messages, or an NPZ or HDF5 (D4RL) file of the D4RL/Minari
    /// transition arrays (told apart by their first bytes).
    pub file: PathBuf,
    /// Dataset name (default: the MCAP metadata's name, else "unnamed").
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
    /// Optimiser steps (Gaussian, FQE) or DSM steps (CDSB); default: the kind's default.
    #[arg(long)]
    pub steps: Option<u32>,
    /// Hidden layer sizes, comma separated (Gaussian, FQE).
    #[arg(long, value_delimiter = ',')]
    pub hidden: Vec<u32>,
    /// FQE: the target policy file whose Q-function is fitted (required for --kind fqe).
    #[arg(long)]
    pub policy: Option<PathBuf>,
    /// FQE: the horizon H the Q-function is for (required for --kind fqe).
    #[arg(long)]
    pub horizon: Option<u32>,
    /// FQE: the discount γ (default 1).
    #[arg(long)]
    pub gamma: Option<f64>,
    /// FQE: layer normalisation in the Q-network, `true` or `false` (default: the service's).
    #[arg(long)]
    pub layer_norm: Option<bool>,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Members of a bootstrap ensemble (intervals then include model uncertainty); default: the
    /// kind's (5 for CDSB, 1 otherwise).
    #[arg(long)]
    pub ensemble: Option<u32>,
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
pub struct DatasetArgs {
    #[command(flatten)]
    pub server: ServerArg,
    /// Dataset id.
    pub dataset: i64,
}

#[derive(Args)]
pub struct DeleteDatasetArgs {
    #[command(flatten)]
    pub server: ServerArg,
    /// Dataset id.
    pub dataset: i64,
    /// Also delete the jobs, models and evaluations built on it (refused without, while any exist).
    #[arg(long)]
    pub force: bool,
}

#[derive(Args)]
pub struct ModelArgs {
    #[command(flatten)]
    pub server: ServerArg,
    /// Model id.
    pub model: i64,
}

#[derive(Args)]
pub struct EvaluationArgs {
    #[command(flatten)]
    pub server: ServerArg,
    /// Evaluation id (as `evaluate` and `evaluations` print it).
    pub evaluation: i64,
}

/// How `evaluate` estimates the value.
#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum EstimatorArg {
    /// Rollouts through the model (--model).
    ModelBased,
    /// Per-decision weighted importance sampling of the logged episodes (--dataset or --model).
    Pdwis,
    /// Trajectory-level weighted importance sampling (--dataset or --model).
    Wis,
    /// Fitted Q evaluation: an FQE model (--model) trained for this policy, horizon and γ.
    Fqe,
    /// Per-decision weighted doubly robust with an FQE model's Q (--model).
    Dr,
    /// The same with a transition model's Q, by rollouts from the logged steps (--model;
    /// --rollouts per value, default 4).
    ModelDr,
}

impl EstimatorArg {
    fn proto(self) -> pb::Estimator {
        match self {
            EstimatorArg::ModelBased => pb::Estimator::ModelBased,
            EstimatorArg::Pdwis => pb::Estimator::Pdwis,
            EstimatorArg::Wis => pb::Estimator::Wis,
            EstimatorArg::Fqe => pb::Estimator::Fqe,
            EstimatorArg::Dr => pb::Estimator::Dr,
            EstimatorArg::ModelDr => pb::Estimator::ModelDr,
        }
    }
}

/// Which interval an importance-sampling or DR estimate carries.
#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum IntervalArg {
    /// The delta-method t-interval.
    T,
    /// The empirical-Bernstein interval (finite-sample, wider).
    Bernstein,
}

/// The noise and bounds of `.onnx` policy files, whose graphs give only the action mean.
#[derive(Args)]
pub struct OnnxArgs {
    /// ONNX policies: Gaussian noise scale per action dimension, comma separated (default: none).
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    pub noise_std: Vec<f64>,
    /// ONNX policies: lower action bounds, comma separated (default: unbounded).
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    pub action_low: Vec<f64>,
    /// ONNX policies: upper action bounds, comma separated (default: unbounded).
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    pub action_high: Vec<f64>,
}

impl OnnxArgs {
    fn given(&self) -> bool {
        !(self.noise_std.is_empty() && self.action_low.is_empty() && self.action_high.is_empty())
    }
}

/// The policy message of a policy file, with its name: an `.onnx` model of the action mean (with
/// `onnx`'s noise and bounds), or a JSON file of either format.
fn policy_file_message(path: &std::path::Path, onnx: &OnnxArgs) -> anyhow::Result<(String, pb::Policy)> {
    let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    if path.extension().is_some_and(|e| e.eq_ignore_ascii_case("onnx")) {
        let model = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
        let message = ope_client::onnx_policy_message(
            &stem,
            model,
            onnx.noise_std.clone(),
            onnx.action_low.clone(),
            onnx.action_high.clone(),
        );
        return Ok((stem, message));
    }
    if onnx.given() {
        bail!("--noise-std, --action-low and --action-high are for .onnx policies; {} carries its own", path.display());
    }
    let policy = ope_client::read_policy(path)?;
    let message = ope_client::policy_message(&policy.name, &policy.policy);
    Ok((policy.name, message))
}

#[derive(Args)]
pub struct EvaluateArgs {
    #[command(flatten)]
    pub server: ServerArg,
    /// Model id (model-based; an FQE model for fqe and dr; importance sampling then weights the
    /// model's training dataset).
    #[arg(long, required_unless_present = "dataset")]
    pub model: Option<i64>,
    /// Dataset id, for importance sampling without a model.
    #[arg(long, conflicts_with = "model")]
    pub dataset: Option<i64>,
    /// The estimator.
    #[arg(long, value_enum, default_value = "model-based")]
    pub estimator: EstimatorArg,
    /// Upper bound on the importance log-weights (default ½ ln n for n episodes).
    #[arg(long)]
    pub log_weight_clip: Option<f64>,
    /// The interval of pdwis, wis and dr (default t; both are printed).
    #[arg(long, value_enum)]
    pub interval: Option<IntervalArg>,
    /// Levels of the return quantiles to report (model-based), e.g. 0.05,0.5,0.95.
    #[arg(long, value_delimiter = ',')]
    pub return_quantiles: Vec<f64>,
    /// Tail shares of the lower-tail CVaRs of the return to report (model-based), e.g. 0.1.
    #[arg(long, value_delimiter = ',')]
    pub cvar: Vec<f64>,
    /// Steps of a diffusion (cdsb) model's sampler for this evaluation instead of the trained
    /// setting (model-based and model-dr): fewer is faster and less exact.
    #[arg(long)]
    pub sampler_steps: Option<u32>,
    /// Split the rollouts into N shards that the workers sharing the database run in parallel
    /// beside the server (model-based, an inline MLP policy, a single model; README "Scaling out").
    #[arg(long)]
    pub shards: Option<u32>,
    /// Count the model error the behaviour policy shows on the model's validation episodes at this
    /// horizon and discount in the interval, as a bound on the bias (model-based; README "Error
    /// bars"): `true` requires it, `false` gives the Monte Carlo interval alone; unset, the server
    /// counts it wherever the model's validation episodes allow.
    #[arg(long, value_name = "BOOL")]
    pub model_error: Option<bool>,
    /// Policy file: JSON (the linear format of docs/data-format.md or an MlpPolicy), or an ONNX
    /// model of the action mean (`.onnx`, with --noise-std and the bounds; model-based only).
    #[arg(long)]
    pub policy: PathBuf,
    #[command(flatten)]
    pub onnx: OnnxArgs,
    /// Horizon H.
    #[arg(long, default_value_t = 200)]
    pub horizon: u32,
    /// Discount γ.
    #[arg(long, default_value_t = 1.0)]
    pub gamma: f64,
    /// Monte Carlo rollouts: model-based, in all (default 1000); model-dr, per Q or V value
    /// (default 4).
    #[arg(long)]
    pub rollouts: Option<u32>,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Confidence level of the interval.
    #[arg(long, default_value_t = 0.95)]
    pub level: f64,
}

#[derive(Args)]
pub struct EvaluateSetArgs {
    #[command(flatten)]
    pub server: ServerArg,
    /// Model id (a transition model).
    #[arg(long)]
    pub model: i64,
    /// Policy files, 2 to 16 (`--policy a.json --policy b.onnx`), ranked against each other: JSON,
    /// or ONNX models of the action mean (all with the same --noise-std and bounds).
    #[arg(long = "policy", required = true, num_args = 1)]
    pub policies: Vec<PathBuf>,
    #[command(flatten)]
    pub onnx: OnnxArgs,
    /// Horizon H.
    #[arg(long, default_value_t = 200)]
    pub horizon: u32,
    /// Discount γ.
    #[arg(long, default_value_t = 1.0)]
    pub gamma: f64,
    /// Monte Carlo rollouts per policy.
    #[arg(long, default_value_t = 1000)]
    pub rollouts: u32,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Confidence level of the intervals.
    #[arg(long, default_value_t = 0.95)]
    pub level: f64,
    /// Give every policy its own random streams (to see what common random numbers gain).
    #[arg(long)]
    pub independent: bool,
    /// Steps of a diffusion (cdsb) model's sampler instead of the trained setting.
    #[arg(long)]
    pub sampler_steps: Option<u32>,
}

pub async fn evaluate_set(args: EvaluateSetArgs, out: Output) -> anyhow::Result<()> {
    let policies =
        args.policies.iter().map(|p| policy_file_message(p, &args.onnx)).collect::<anyhow::Result<Vec<_>>>()?;
    let request = pb::EvaluatePolicySetRequest {
        model_id: args.model,
        policies: policies.into_iter().map(|(_, message)| message).collect(),
        horizon: args.horizon,
        gamma: args.gamma,
        rollouts: args.rollouts,
        seed: args.seed,
        confidence_level: args.level,
        independent_streams: args.independent,
        sampler_steps: args.sampler_steps,
        ..Default::default()
    };
    let bar = out.bar(rollout_bar());
    let client = args.server.connect().await?;
    let set = client
        .evaluate_policy_set(request, |p| {
            bar.set_length(p.rollouts_total);
            bar.set_position(p.rollouts_done);
        })
        .await;
    bar.finish_and_clear();
    report_policy_set(&client, set?, out).await
}

/// A finished policy set: its ranking for people, the stored evaluation in JSON mode.
async fn report_policy_set(client: &Client, evaluated: ope_client::EvaluatedSet, out: Output) -> anyhow::Result<()> {
    match out {
        Output::Text => {
            print_policy_set(evaluated.evaluation_id, &evaluated.set);
            Ok(())
        }
        Output::Json => out.emit(&client.get_evaluation(evaluated.evaluation_id).await?, || {}),
    }
}

fn print_policy_set(evaluation_id: i64, set: &pb::PolicySetEstimate) {
    let streams = if set.independent_streams { "independent streams" } else { "common random numbers" };
    println!(
        "evaluation {evaluation_id}: {} policies, H = {}, γ = {}, {} rollouts each, {}, {}; {:.2}s",
        set.policies.len(),
        set.horizon,
        set.gamma,
        set.rollouts,
        set.estimator,
        streams,
        set.wall_time_seconds
    );
    println!("rank  policy                value      s.e.   P(best)  E[regret]  gap to top");
    for &j in &set.ranking {
        let p = &set.policies[j as usize];
        let e = p.estimate.clone().unwrap_or_default();
        println!(
            "{:>4}  {:<18} {:>10.4} {:>9.4} {:>9.3} {:>10.4} {:>11.4}",
            p.rank, p.policy_name, e.value, e.standard_error, p.probability_best, p.expected_regret, p.gap_to_top
        );
    }
    println!("pairwise differences (paired rollouts):");
    for d in &set.differences {
        let i = d.interval.unwrap_or_default();
        let name = |k: u32| set.policies[k as usize].policy_name.as_str();
        println!(
            "  {} − {}: {:.4} ± {:.4} (s.e.), {:.0}% interval [{:.4}, {:.4}], return correlation {:.3}",
            name(d.first),
            name(d.second),
            d.difference,
            d.standard_error,
            i.level * 100.0,
            i.low,
            i.high,
            d.correlation
        );
    }
}

/// A dataset file a command wrote.
#[derive(Serialize)]
#[serde(rename_all = "camelCase")]
struct DatasetFile {
    path: PathBuf,
    steps: usize,
    episodes: usize,
    bytes: usize,
}

impl DatasetFile {
    /// Writes an MCAP dataset file.
    fn write(path: &std::path::Path, bytes: &[u8], dataset: &ope_core::Dataset) -> anyhow::Result<DatasetFile> {
        std::fs::write(path, bytes).with_context(|| format!("writing {}", path.display()))?;
        Ok(DatasetFile {
            path: path.to_path_buf(),
            steps: dataset.len(),
            episodes: dataset.episode_count(),
            bytes: bytes.len(),
        })
    }

    fn print(&self) {
        println!(
            "wrote {} ({} steps, {} episodes, {} bytes)",
            self.path.display(),
            self.steps,
            self.episodes,
            self.bytes
        );
    }
}

/// A target policy file `generate` wrote, with its true value.
#[derive(Serialize)]
#[serde(rename_all = "camelCase")]
struct PolicyFileWritten {
    path: PathBuf,
    name: &'static str,
    true_value: f64,
    horizon: u32,
    gamma: f64,
}

#[derive(Serialize)]
#[serde(rename_all = "camelCase")]
struct Generated {
    dataset: DatasetFile,
    policies: Vec<PolicyFileWritten>,
}

pub fn generate(args: GenerateArgs, out: Output) -> anyhow::Result<()> {
    let demo = ope_envs::LinearGaussian::demo();
    let dataset = crate::demo::generate_dataset(&demo, args.episodes, args.seed);
    let bytes = ope_client::mcap_bytes(&dataset, &crate::demo::metadata("linear-gaussian"))?;
    let mut generated = Generated { dataset: DatasetFile::write(&args.out, &bytes, &dataset)?, policies: Vec::new() };
    if let Some(folder) = args.policies {
        std::fs::create_dir_all(&folder)?;
        for (name, policy, truth) in crate::demo::targets(&demo) {
            let path = folder.join(format!("{name}.json"));
            std::fs::write(&path, serde_json::to_string_pretty(&policy)?)?;
            generated.policies.push(PolicyFileWritten {
                path,
                name,
                true_value: truth,
                horizon: crate::demo::HORIZON,
                gamma: 1.0,
            });
        }
    }
    out.emit(&generated, || {
        generated.dataset.print();
        for p in &generated.policies {
            println!("wrote {} (true value {:.4} at H = {}, γ = 1)", p.path.display(), p.true_value, p.horizon);
        }
    })
}

pub fn convert(args: ConvertArgs, out: Output) -> anyhow::Result<()> {
    let arrays = std::fs::read(&args.file).with_context(|| format!("reading {}", args.file.display()))?;
    let stem = args.file.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    let metadata = BTreeMap::from([("name".to_string(), args.name.unwrap_or(stem))]);
    let converted = if arrays.starts_with(ope_client::HDF5_MAGIC) {
        ope_client::mcap_from_hdf5(&arrays, &metadata)
    } else {
        ope_client::mcap_from_npz(&arrays, &metadata)
    };
    let (bytes, dataset) = converted.with_context(|| format!("converting {}", args.file.display()))?;
    let written = DatasetFile::write(&args.out, &bytes, &dataset)?;
    out.emit(&written, || written.print())
}

/// The first bytes of a zip archive, which an NPZ file is.
pub const ZIP_MAGIC: &[u8] = b"PK\x03\x04";

pub async fn upload(args: UploadArgs, out: Output) -> anyhow::Result<()> {
    let bytes = std::fs::read(&args.file).with_context(|| format!("reading {}", args.file.display()))?;
    let name = args.name.unwrap_or_default();
    let client = args.server.connect().await?;
    let dataset = if bytes.starts_with(ZIP_MAGIC) {
        client.upload_npz(&name, &args.description, &bytes).await?
    } else if bytes.starts_with(ope_client::HDF5_MAGIC) {
        client.upload_hdf5(&name, &args.description, &bytes).await?
    } else {
        client.upload_mcap(&name, &args.description, &bytes).await?
    };
    out.emit(&dataset, || print_dataset(&dataset))
}

fn print_dataset(d: &pb::Dataset) {
    let s = d.statistics.clone().unwrap_or_default();
    println!(
        "dataset {} {:?}: {} steps, {} episodes ({} terminal, {} truncated), obs dim {}, action dim {}, behaviour log-probs: {}",
        d.id, d.name, s.steps, s.episodes, s.terminal_episodes, s.truncated_episodes, s.observation_dim, s.action_dim, s.has_behavior_log_probs
    );
}

/// The model kind named `name` (`gaussian` is `MODEL_KIND_GAUSSIAN`): read off the proto enum, so
/// that a kind the service registers needs no list here.
fn kind(name: &str) -> anyhow::Result<pb::ModelKind> {
    match pb::ModelKind::from_str_name(&format!("MODEL_KIND_{}", name.to_uppercase())) {
        Some(kind) if kind != pb::ModelKind::Unspecified => Ok(kind),
        _ => bail!("unknown model kind {name:?} (the API's ModelKind values in lower case, such as gaussian or cdsb)"),
    }
}

pub async fn train(args: TrainArgs, out: Output) -> anyhow::Result<()> {
    let client = args.server.connect().await?;
    let kind = kind(&args.kind)?;
    let hyperparameters = match kind {
        pb::ModelKind::Gaussian => {
            Some(pb::create_training_job_request::Hyperparameters::Gaussian(pb::GaussianHyperparameters {
                hidden_sizes: args.hidden.clone(),
                steps: args.steps,
                ..Default::default()
            }))
        }
        pb::ModelKind::Cdsb => Some(pb::create_training_job_request::Hyperparameters::Cdsb(pb::CdsbHyperparameters {
            dsm_steps: args.steps,
            ..Default::default()
        })),
        pb::ModelKind::Fqe => {
            let (Some(path), Some(horizon)) = (&args.policy, args.horizon) else {
                bail!("--kind fqe fits the Q-function of one policy at one horizon: give --policy and --horizon");
            };
            let policy = ope_client::read_policy(path)?;
            Some(pb::create_training_job_request::Hyperparameters::Fqe(pb::FqeHyperparameters {
                policy: Some(ope_client::policy_message(&policy.name, &policy.policy)),
                horizon,
                gamma: args.gamma,
                hidden_sizes: args.hidden.clone(),
                steps: args.steps,
                layer_norm: args.layer_norm,
                ..Default::default()
            }))
        }
        // Other kinds train at their defaults.
        _ => None,
    };
    let job = client
        .create_training_job(pb::CreateTrainingJobRequest {
            dataset_id: args.dataset,
            kind: kind as i32,
            hyperparameters,
            seed: args.seed,
            ensemble_size: args.ensemble,
            ..Default::default()
        })
        .await?;
    if !args.watch {
        return out.emit(&job, || println!("job {} queued", job.id));
    }
    if out == Output::Text {
        println!("job {} queued", job.id);
    }
    let done = watch_job(&client, job.id, out).await?;
    report_job(&done, out)
}

/// A progress bar for training; `update` shows a job's reported progress on it.
pub struct JobBar(ProgressBar);

impl JobBar {
    pub fn new(job: i64) -> JobBar {
        let bar = ProgressBar::new(1);
        bar.set_style(
            ProgressStyle::with_template("{spinner} job {prefix} [{bar:30}] {pos}/{len} {msg}")
                .expect("valid template")
                .progress_chars("=> "),
        );
        bar.set_prefix(job.to_string());
        bar.enable_steady_tick(Duration::from_millis(200));
        JobBar(bar)
    }

    pub fn update(&self, job: &pb::Job) {
        if let Some(p) = &job.progress {
            self.0.set_length(p.total_steps.max(1));
            self.0.set_position(p.step);
            let val = p.validation_loss.map(|v| format!(" val {v:.4}")).unwrap_or_default();
            self.0.set_message(format!("{} loss {:.4}{val} eta {:.0}s", p.stage, p.train_loss, p.eta_seconds));
        }
    }
}

impl Drop for JobBar {
    fn drop(&mut self) {
        self.0.finish_and_clear();
    }
}

/// Follows a job (with a progress bar for people) and returns its final state.
async fn watch_job(client: &Client, job: i64, out: Output) -> anyhow::Result<pb::Job> {
    let bar = (out == Output::Text).then(|| JobBar::new(job));
    Ok(client.watch_job(job, |j| bar.iter().for_each(|b| b.update(j))).await?)
}

/// A finished job: its model, or (as the error) why it has none. In JSON mode the job itself is
/// printed either way.
fn report_job(job: &pb::Job, out: Output) -> anyhow::Result<()> {
    let model = ope_client::model_of(job);
    out.emit(job, || {
        if let Ok(model) = &model {
            println!("job {} succeeded: model {model}", job.id);
        }
    })?;
    model?;
    Ok(())
}

pub async fn watch(args: WatchArgs, out: Output) -> anyhow::Result<()> {
    let job = watch_job(&args.server.connect().await?, args.job, out).await?;
    report_job(&job, out)
}

pub async fn job(args: WatchArgs, out: Output) -> anyhow::Result<()> {
    let job = args.server.connect().await?.get_job(args.job).await?;
    out.emit(&job, || print_job(&job))
}

pub async fn jobs(args: ServerArg, out: Output) -> anyhow::Result<()> {
    let jobs = args.connect().await?.list_jobs().await?;
    out.emit(&jobs, || jobs.iter().for_each(print_job))
}

pub async fn cancel_job(args: WatchArgs, out: Output) -> anyhow::Result<()> {
    let job = args.server.connect().await?.cancel_job(args.job).await?;
    out.emit(&job, || {
        println!("job {}: cancel requested", job.id);
        print_job(&job);
    })
}

/// One line per job: its state, progress or outcome.
fn print_job(job: &pb::Job) {
    let state = pb::JobState::try_from(job.state).unwrap_or_default().as_str_name();
    let state = state.trim_start_matches("JOB_STATE_").to_lowercase();
    let kind = pb::ModelKind::try_from(job.kind).unwrap_or_default().as_str_name();
    let kind = kind.trim_start_matches("MODEL_KIND_").to_lowercase();
    let outcome = match (job.model_id, &job.progress) {
        (Some(model), _) => format!(": model {model}"),
        (None, Some(p)) if p.total_steps > 0 => format!(": {} step {} of {}", p.stage, p.step, p.total_steps),
        _ => String::new(),
    };
    let error = if job.error.is_empty() { String::new() } else { format!(": {}", job.error) };
    println!(
        "job {} [{state}] {kind} on dataset {}, seed {}, attempts {}{outcome}{error}",
        job.id, job.dataset_id, job.seed, job.attempts
    );
}

pub async fn evaluate(args: EvaluateArgs, out: Output) -> anyhow::Result<()> {
    let (policy_name, policy) = policy_file_message(&args.policy, &args.onnx)?;
    let rolls_out = matches!(args.estimator, EstimatorArg::ModelBased | EstimatorArg::ModelDr);
    let request = pb::EvaluatePolicyRequest {
        model_id: args.model.unwrap_or(0),
        dataset_id: args.dataset,
        policy: Some(policy),
        horizon: args.horizon,
        gamma: args.gamma,
        // Unset, the service's default for the estimator.
        rollouts: if rolls_out { args.rollouts.unwrap_or(0) } else { 0 },
        seed: args.seed,
        confidence_level: args.level,
        estimator: args.estimator.proto() as i32,
        log_weight_clip: args.log_weight_clip,
        interval_method: match args.interval {
            None => pb::IntervalMethod::Unspecified,
            Some(IntervalArg::T) => pb::IntervalMethod::StudentT,
            Some(IntervalArg::Bernstein) => pb::IntervalMethod::EmpiricalBernstein,
        } as i32,
        return_quantile_levels: args.return_quantiles.clone(),
        cvar_levels: args.cvar.clone(),
        sampler_steps: args.sampler_steps,
        shards: args.shards,
        include_model_error: args.model_error,
        ..Default::default()
    };
    let bar = out.bar(rollout_bar());
    let client = args.server.connect().await?;
    let evaluated = client.evaluate(request, |p| show_progress(&bar, p)).await;
    bar.finish_and_clear();
    report_evaluation(&client, &policy_name, evaluated?, out).await
}

/// A finished evaluation: its estimate for people, the stored evaluation (`GetEvaluation`'s
/// message, as `evaluation` prints it) in JSON mode.
async fn report_evaluation(
    client: &Client,
    policy_name: &str,
    evaluated: ope_client::Evaluated,
    out: Output,
) -> anyhow::Result<()> {
    match out {
        Output::Text => print_estimate(policy_name, evaluated),
        Output::Json => out.emit(&client.get_evaluation(evaluated.evaluation_id).await?, || {}),
    }
}

/// A rollout progress report on `bar`.
fn show_progress(bar: &ProgressBar, p: &pb::EvaluationProgress) {
    bar.set_length(p.rollouts_total);
    bar.set_position(p.rollouts_done);
    bar.set_message(format!("{:.4} ± {:.4}", p.running_estimate, p.running_standard_error));
}

pub async fn watch_evaluation(args: EvaluationArgs, out: Output) -> anyhow::Result<()> {
    let bar = out.bar(rollout_bar());
    let client = args.server.connect().await?;
    let watched = client.watch_evaluation(args.evaluation, |p| show_progress(&bar, p)).await;
    bar.finish_and_clear();
    match watched? {
        ope_client::Watched::Policy(evaluated) => {
            let name = evaluated.estimate.policy_name.clone();
            report_evaluation(&client, &name, *evaluated, out).await
        }
        ope_client::Watched::PolicySet(set) => report_policy_set(&client, set, out).await,
    }
}

pub async fn cancel_evaluation(args: EvaluationArgs, out: Output) -> anyhow::Result<()> {
    let evaluation = args.server.connect().await?.cancel_evaluation(args.evaluation).await?;
    out.emit(&evaluation, || println!("evaluation {}: cancel requested; it stops within a rollout step", evaluation.id))
}

pub async fn evaluation(args: EvaluationArgs, out: Output) -> anyhow::Result<()> {
    let evaluation = args.server.connect().await?.get_evaluation(args.evaluation).await?;
    out.emit(&evaluation, || print_evaluation(&evaluation))
}

pub async fn evaluations(args: ServerArg, out: Output) -> anyhow::Result<()> {
    let evaluations = args.connect().await?.list_evaluations().await?;
    out.emit(&evaluations, || evaluations.iter().for_each(print_evaluation))
}

/// One line per evaluation: its state, and its estimate, progress or error.
fn print_evaluation(e: &pb::Evaluation) {
    let state = pb::EvaluationState::try_from(e.state).unwrap_or_default().as_str_name();
    let state = state.trim_start_matches("EVALUATION_STATE_").to_lowercase();
    let subject = if e.model_id != 0 { format!("model {}", e.model_id) } else { format!("dataset {}", e.dataset_id) };
    let outcome = match (&e.estimate, &e.policy_set, &e.progress) {
        (Some(v), _, _) => format!("{} = {:.4} ± {:.4} ({})", v.policy_name, v.value, v.standard_error, v.estimator),
        (None, Some(set), _) => {
            let best = set.ranking.first().and_then(|&j| set.policies.get(j as usize));
            let best = best.map_or(String::new(), |p| format!(", best {}", p.policy_name));
            format!("policy set of {} ({}){best}", set.policies.len(), set.estimator)
        }
        (None, None, Some(p)) => format!("{} of {} rollouts", p.rollouts_done, p.rollouts_total),
        (None, None, None) => String::new(),
    };
    let error = if e.error.is_empty() { String::new() } else { format!(": {}", e.error) };
    println!("evaluation {} [{state}] {subject}: {outcome}{error}", e.id);
}

/// An estimate as `evaluate` and `watch-evaluation` print it.
fn print_estimate(policy_name: &str, evaluated: ope_client::Evaluated) -> anyhow::Result<()> {
    let (e, id) = (evaluated.estimate, evaluated.evaluation_id);
    let i = e.interval.unwrap_or_default();
    println!(
        "evaluation {id}: {} = {:.4} ± {:.4} (s.e.), {:.0}% interval [{:.4}, {:.4}] (H = {}, γ = {}, {} rollouts, {}; per-step {:.5}); {:.2}s",
        policy_name, e.value, e.standard_error, i.level * 100.0, i.low, i.high, e.horizon, e.gamma, e.rollouts, e.estimator, e.normalized_value, e.wall_time_seconds
    );
    if let Some(m) = e.model_error {
        let base = m.base_interval.unwrap_or_default();
        println!(
            "  model error: the behaviour policy's model − logged value {:+.4} [{:+.4}, {:+.4}] over {} windows of {} \
             validation episodes bound the bias by {:.4}; the interval is the bias-aware one at that bound (rollouts alone: \
             [{:.4}, {:.4}])",
            m.difference, m.difference_low, m.difference_high, m.windows, m.episodes, m.bound, base.low, base.high
        );
    }
    if let Some(w) = e.importance {
        let (b, t) = (w.bernstein_interval.unwrap_or_default(), w.t_interval.unwrap_or_default());
        println!(
            "  importance weights: effective sample size {:.1} at t = H-1 (min {:.1}), {} of {} clipped at log-weight {:.3}; \
             t-interval [{:.4}, {:.4}], empirical-Bernstein interval [{:.4}, {:.4}]; {} episodes truncated before H",
            w.effective_sample_size, w.min_effective_sample_size, w.clipped_weights, w.weights, w.log_weight_clip, t.low, t.high,
            b.low, b.high, w.truncated_before_horizon
        );
        match w.behavior_fit {
            Some(f) => println!(
                "  propensities estimated: behaviour policy fitted to the logged actions (σ {:?}, {} actions at a bound, \
                 log-likelihood {:.4} per step)",
                f.noise_std, f.censored_actions, f.mean_log_likelihood
            ),
            None => println!("  propensities logged with the data"),
        }
    }
    if let Some(d) = e.return_distribution {
        for q in d.quantiles {
            let i = q.interval.unwrap_or_default();
            println!(
                "  return quantile {}: {:.4}, {:.0}% interval [{:.4}, {:.4}]",
                q.level,
                q.value,
                i.level * 100.0,
                i.low,
                i.high
            );
        }
        for c in d.cvar {
            let i = c.interval.unwrap_or_default();
            println!(
                "  return CVaR {} (mean of the worst {}%): {:.4} ± {:.4} (s.e.), {:.0}% interval [{:.4}, {:.4}]",
                c.level,
                c.level * 100.0,
                c.value,
                c.standard_error,
                i.level * 100.0,
                i.low,
                i.high
            );
        }
    }
    Ok(())
}

pub async fn datasets(args: ServerArg, out: Output) -> anyhow::Result<()> {
    let datasets = args.connect().await?.list_datasets().await?;
    out.emit(&datasets, || datasets.iter().for_each(print_dataset))
}

pub async fn dataset(args: DatasetArgs, out: Output) -> anyhow::Result<()> {
    let dataset = args.server.connect().await?.get_dataset(args.dataset).await?;
    out.emit(&dataset, || print_dataset(&dataset))
}

pub async fn delete_dataset(args: DeleteDatasetArgs, out: Output) -> anyhow::Result<()> {
    args.server.connect().await?.delete_dataset(args.dataset, args.force).await?;
    let deleted = serde_json::json!({ "deleted": args.dataset.to_string(), "force": args.force });
    out.emit(&deleted, || {
        let what = if args.force { " with its jobs, models and evaluations" } else { "" };
        println!("dataset {} deleted{what}", args.dataset)
    })
}

pub async fn models(args: ServerArg, out: Output) -> anyhow::Result<()> {
    let models = args.connect().await?.list_models().await?;
    out.emit(&models, || models.iter().for_each(print_model))
}

pub async fn model(args: ModelArgs, out: Output) -> anyhow::Result<()> {
    let model = args.server.connect().await?.get_model(args.model).await?;
    out.emit(&model, || print_model(&model))
}

/// A model's line and its self-check.
fn print_model(m: &pb::Model) {
    println!(
        "model {} {:?}: kind {:?}, dataset {}, job {}, dims {}/{}",
        m.id,
        m.name,
        pb::ModelKind::try_from(m.kind).unwrap_or_default(),
        m.dataset_id,
        m.job_id,
        m.observation_dim,
        m.action_dim
    );
    print_self_check(m);
}

/// The model's self-check on its held-out episodes, indented under its line.
pub(crate) fn print_self_check(m: &pb::Model) {
    let Some(c) = &m.self_check else {
        if !m.self_check_skipped.is_empty() {
            println!("  self-check: none ({})", m.self_check_skipped);
        }
        return;
    };
    let level = 100.0 * c.confidence_level;
    println!("  self-check on {} held-out episodes ({level:.0}% intervals):", c.held_out_episodes);
    for b in &c.behavior_value {
        let (Some(model), Some(logged), Some(diff)) = (&b.model, &b.logged, &b.difference) else { continue };
        let relative = b.relative_difference.map_or(String::new(), |r| format!(", {:+.1}%", 100.0 * r));
        println!(
            "    behaviour policy, H={} γ={}: model {:.2} [{:.2}, {:.2}] vs logged {:.2} [{:.2}, {:.2}] over {} windows of {} episodes; difference {:+.2} [{:+.2}, {:+.2}]{relative}",
            b.horizon, b.gamma, model.mean, model.low, model.high, logged.mean, logged.low, logged.high, b.windows,
            b.episodes, diff.mean, diff.low, diff.high
        );
    }
    if let Some(t) = &c.transitions {
        println!(
            "    next states: energy score {:.4} (ignoring (s, a): {:.4}) over {} transitions × {} samples; reward RMSE {:.3} sd",
            t.energy_score, t.marginal_energy_score, t.transitions, t.samples_per_transition, t.relative_reward_rmse
        );
    }
    if let Some(t) = &c.termination {
        let auc = t.auc.map_or("n/a".to_string(), |a| format!("{a:.3}"));
        println!(
            "    termination: Brier {:.5}, AUC {auc}, predicted rate {:.5} vs observed {:.5} ({} of {} transitions)",
            t.brier_score, t.predicted_rate, t.observed_rate, t.terminal_transitions, t.transitions
        );
    }
}

/// A progress bar over rollouts; `{msg}` shows a running estimate where the caller sets one.
fn rollout_bar() -> ProgressBar {
    let bar = ProgressBar::new(1);
    bar.set_style(
        ProgressStyle::with_template("{spinner} rollouts [{bar:30}] {pos}/{len} {msg}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kinds_are_read_off_the_proto_enum() {
        assert_eq!(kind("gaussian").unwrap(), pb::ModelKind::Gaussian);
        assert_eq!(kind("cdsb").unwrap(), pb::ModelKind::Cdsb);
        assert!(kind("unspecified").is_err());
        assert!(kind("nope").unwrap_err().to_string().contains("\"nope\""));
    }
}
