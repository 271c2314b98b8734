//! `bench-ope`: runs the off-policy evaluation benchmark against the service and writes its report.

use std::{path::PathBuf, time::Instant};

use anyhow::{bail, Context};
use clap::{Args, Parser, Subcommand};
use ope_bench::{
    command_line, generate_task, load_task, load_tasks, run_task, speed_check, thread_settings, today_utc,
    write_report, BenchResults, EnvKind, GenerateSettings, Machine, Mode, Service, SpeedResult,
};

/// The OPE benchmark: upload logged datasets, train each model kind, evaluate every target policy
/// and score the estimates against the true values.
#[derive(Parser)]
#[command(name = "bench-ope", version)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the benchmark on every task folder under --data and write results.json (and a report).
    Run(Box<RunArgs>),
    /// Write the Markdown report (and its SVG plots in benchmarks/ beside it) from results files.
    Report(ReportArgs),
    /// Write a task folder in the shared-data format from a reference environment.
    Generate(GenerateArgs),
    /// Time one evaluation of the default model kind's sampler on a task (1000 rollouts × H = 200).
    Speed(SpeedArgs),
}

#[derive(Args)]
struct ServiceArgs {
    /// URL of a running service (default: start one in this process on a fresh temporary database).
    #[arg(long)]
    server: Option<String>,
    /// Threads of the in-process service's sampler (default: every core).
    #[arg(long, env = "OPE_SAMPLER_THREADS")]
    sampler_threads: Option<usize>,
}

impl ServiceArgs {
    async fn service(&self) -> anyhow::Result<Service> {
        Ok(match &self.server {
            Some(url) => Service::connect(url).await?,
            None => Service::start_in_process(self.sampler_threads).await?,
        })
    }
}

#[derive(Args)]
struct RunArgs {
    /// Folder with one subfolder per task (dataset.mcap, policies/, ground_truth.json).
    #[arg(long)]
    data: PathBuf,
    #[command(flatten)]
    service: ServiceArgs,
    /// Estimators to benchmark, comma separated: model kinds (`KIND-ensembleK` trains a bootstrap
    /// ensemble of K), `pdwis` and `wis` (importance sampling of the logged episodes; nothing
    /// is trained, and deterministic targets are skipped), `fqe` and `dr` (an FQE model trained
    /// per target policy, shared by the two; DR skips deterministic targets), or `KIND+dr`
    /// (model-based DR with the model `KIND` trains, as in `gaussian+dr`).
    #[arg(long, value_delimiter = ',', default_value = "gaussian,cdsb")]
    estimators: Vec<String>,
    /// Quick (small models, 200 rollouts) or full (each kind's defaults, 1000 rollouts).
    #[arg(long, value_enum, default_value = "quick")]
    mode: Mode,
    /// Only these tasks (folder names, comma separated).
    #[arg(long, value_delimiter = ',')]
    tasks: Vec<String>,
    /// Also score the paper's unit (γ = 0.99 over the time limit); on by default in full mode.
    #[arg(long)]
    secondary: bool,
    /// Score the primary setting only, also in full mode (the paper's unit doubles the FQE
    /// models, one per setting).
    #[arg(long, conflicts_with = "secondary")]
    primary_only: bool,
    /// Rollouts per evaluation (default: the mode's).
    #[arg(long)]
    rollouts: Option<u32>,
    /// Rollouts per evaluation in the paper's unit (default: as `--rollouts`).
    #[arg(long)]
    secondary_rollouts: Option<u32>,
    /// Rollouts per Q or V value of model-based DR (`KIND+dr`; default: the service's, 4).
    #[arg(long)]
    model_dr_rollouts: Option<u32>,
    /// Seed of training and evaluation.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Layer normalisation in FQE's Q-network, `true` or `false` (default: the service's).
    #[arg(long)]
    fqe_layer_norm: Option<bool>,
    /// FQE optimiser steps (default: the mode's).
    #[arg(long)]
    fqe_steps: Option<u32>,
    /// FQE steps between target-network copies (default: the mode's).
    #[arg(long)]
    fqe_target_update_every: Option<u32>,
    /// Residual MLP width of every CDSB variant (default: the mode's).
    #[arg(long)]
    cdsb_hidden_size: Option<u32>,
    /// Residual blocks of every CDSB variant (default: the mode's).
    #[arg(long)]
    cdsb_blocks: Option<u32>,
    /// DSM steps of every CDSB variant (default: the mode's).
    #[arg(long)]
    cdsb_dsm_steps: Option<u32>,
    /// Training batch size of every CDSB variant (default: the mode's).
    #[arg(long)]
    cdsb_batch_size: Option<u32>,
    /// DSM learning-rate schedule of every CDSB variant, `constant` or `cosine` (default: the
    /// service's).
    #[arg(long)]
    cdsb_lr_schedule: Option<String>,
    /// VE σmax of every CDSB variant (default: the service's, from the data). A short σmax with a
    /// `-gaussref` variant is the informative-reference bridge.
    #[arg(long)]
    cdsb_sigma_max: Option<f64>,
    /// Bridge stages of the `cdsb` variants (default: the mode's).
    #[arg(long)]
    cdsb_bridge_stages: Option<u32>,
    /// Learning rate of the bridge stages (default: the service's).
    #[arg(long)]
    cdsb_bridge_lr: Option<f64>,
    /// Also evaluate every diffusion model (CDSB variants) at these sampler steps, comma
    /// separated, on the same trained weights: one more row each, named `KIND@N`.
    #[arg(long, value_delimiter = ',')]
    sampler_steps: Vec<u32>,
    /// Also evaluate every model-based estimator with the model error of its behaviour check in
    /// the interval (`include_model_error` true, the service's default): one more row each, named
    /// `KIND+model-error`, in the primary setting only. The unsuffixed rows ask for the Monte Carlo
    /// interval alone.
    #[arg(long)]
    model_error_interval: bool,
    /// Share of episodes held out from every model-based training, whose behaviour check they
    /// carry (default: the service's).
    #[arg(long)]
    validation_fraction: Option<f64>,
    /// Output folder for results.json.
    #[arg(long)]
    out: PathBuf,
    /// Also write the Markdown report of this run here.
    #[arg(long)]
    report: Option<PathBuf>,
}

#[derive(Args)]
struct ReportArgs {
    /// results.json files, one section each, in order.
    #[arg(long, required = true)]
    json: Vec<PathBuf>,
    /// Speed-check JSON files from `bench-ope speed`.
    #[arg(long)]
    speed: Vec<PathBuf>,
    /// The Markdown file; plots go to benchmarks/ beside it.
    #[arg(long, default_value = "BENCHMARKS.md")]
    out: PathBuf,
}

#[derive(Args)]
struct GenerateArgs {
    /// The task folder to write.
    #[arg(long)]
    out: PathBuf,
    /// The reference environment.
    #[arg(long, value_enum)]
    env: EnvKind,
    /// Logged episodes.
    #[arg(long, default_value_t = 200)]
    episodes: usize,
    /// On-policy episodes per Monte Carlo true value.
    #[arg(long, default_value_t = 1000)]
    truth_episodes: usize,
    /// Seed of the logged data (the ground truth uses seed + 1000000).
    #[arg(long, default_value_t = 100_000)]
    seed: u64,
}

#[derive(Args)]
struct SpeedArgs {
    /// The task folder.
    #[arg(long)]
    task: PathBuf,
    #[command(flatten)]
    service: ServiceArgs,
    /// Model kind.
    #[arg(long, default_value = "cdsb")]
    estimator: String,
    /// DSM (or Gaussian) training steps: the timing needs the default architecture, not trained weights.
    #[arg(long, default_value_t = 200)]
    train_steps: u32,
    /// Head training steps (CDSB), enough for the termination head to learn the episode lengths.
    #[arg(long, default_value_t = 1000)]
    head_steps: u32,
    /// Rollouts.
    #[arg(long, default_value_t = 1000)]
    rollouts: u32,
    /// Horizon.
    #[arg(long, default_value_t = 200)]
    horizon: u32,
    /// The target, in seconds.
    #[arg(long, default_value_t = 30.0)]
    target_s: f64,
    /// Evaluate with this many sampler steps instead of the trained setting (diffusion models).
    #[arg(long)]
    sampler_steps: Option<u32>,
    /// The JSON file to write.
    #[arg(long)]
    out: PathBuf,
}

fn read_json<T: serde::de::DeserializeOwned>(path: &PathBuf) -> anyhow::Result<T> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

fn write_json(path: &PathBuf, value: &impl serde::Serialize) -> anyhow::Result<()> {
    if let Some(dir) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    std::fs::write(path, serde_json::to_string_pretty(value)?).with_context(|| format!("writing {}", path.display()))
}

async fn run(args: RunArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    let mut tasks = load_tasks(&args.data)?;
    if !args.tasks.is_empty() {
        tasks.retain(|t| args.tasks.contains(&t.name));
    }
    if tasks.is_empty() {
        bail!("no task folders (with dataset.mcap) under {}", args.data.display());
    }
    let mut settings = args.mode.settings(args.estimators.clone());
    settings.secondary = (settings.secondary || args.secondary) && !args.primary_only;
    settings.seed = args.seed;
    if let Some(n) = args.rollouts {
        settings.rollouts = n;
    }
    settings.secondary_rollouts = args.secondary_rollouts;
    settings.model_dr_rollouts = args.model_dr_rollouts;
    settings.sampler_steps = args.sampler_steps.clone();
    settings.model_error_interval = args.model_error_interval;
    settings.validation_fraction = args.validation_fraction;
    settings.fqe.layer_norm = args.fqe_layer_norm.or(settings.fqe.layer_norm);
    settings.fqe.steps = args.fqe_steps.or(settings.fqe.steps);
    settings.fqe.target_update_every = args.fqe_target_update_every.or(settings.fqe.target_update_every);
    settings.cdsb.hidden_size = args.cdsb_hidden_size.or(settings.cdsb.hidden_size);
    settings.cdsb.blocks = args.cdsb_blocks.or(settings.cdsb.blocks);
    settings.cdsb.dsm_steps = args.cdsb_dsm_steps.or(settings.cdsb.dsm_steps);
    settings.cdsb.batch_size = args.cdsb_batch_size.or(settings.cdsb.batch_size);
    settings.cdsb.lr_schedule = args.cdsb_lr_schedule.clone().or(settings.cdsb.lr_schedule);
    settings.cdsb.sigma_max = args.cdsb_sigma_max.or(settings.cdsb.sigma_max);
    settings.cdsb.bridge_stages = args.cdsb_bridge_stages.or(settings.cdsb.bridge_stages);
    settings.cdsb.bridge_lr = args.cdsb_bridge_lr.or(settings.cdsb.bridge_lr);
    let service = args.service.service().await?;
    let mut results = BenchResults {
        command: command_line(),
        mode: args.mode,
        machine: Machine::detect(),
        date: today_utc(),
        server: service.description.clone(),
        threads: thread_settings(),
        seed: args.seed,
        tasks: Vec::new(),
        wall_s: 0.0,
    };
    let path = args.out.join("results.json");
    for task in &tasks {
        let result = run_task(&service, task, &settings, &mut |line| eprintln!("{line}"))
            .await
            .with_context(|| format!("task {}", task.name))?;
        results.tasks.push(result);
        results.wall_s = started.elapsed().as_secs_f64();
        // Written after every task, so a long run that stops keeps what it measured.
        write_json(&path, &results)?;
    }
    service.shutdown().await?;
    eprintln!("wrote {} ({:.0} s)", path.display(), results.wall_s);
    if let Some(report) = &args.report {
        write_report(std::slice::from_ref(&results), &[], &command_line(), report)?;
        eprintln!("wrote {}", report.display());
    }
    Ok(())
}

fn report(args: ReportArgs) -> anyhow::Result<()> {
    let mut runs: Vec<BenchResults> = args.json.iter().map(read_json).collect::<anyhow::Result<_>>()?;
    for (run, path) in runs.iter_mut().zip(&args.json) {
        run.rescore().with_context(|| format!("scoring {}", path.display()))?;
    }
    let speeds: Vec<SpeedResult> = args.speed.iter().map(read_json).collect::<anyhow::Result<_>>()?;
    write_report(&runs, &speeds, &command_line(), &args.out)?;
    eprintln!("wrote {}", args.out.display());
    Ok(())
}

fn generate(args: GenerateArgs) -> anyhow::Result<()> {
    let settings = GenerateSettings {
        env: args.env,
        episodes: args.episodes,
        truth_episodes: args.truth_episodes,
        seed: args.seed,
    };
    let truth = generate_task(&args.out, &settings)?;
    let targets = truth.policies.values().filter(|p| p.role == "target").count();
    eprintln!("wrote {} ({} episodes, {targets} targets, {})", args.out.display(), args.episodes, truth.protocol);
    Ok(())
}

async fn speed(args: SpeedArgs) -> anyhow::Result<()> {
    let task = load_task(&args.task)?;
    let mut settings = Mode::Full.settings(vec![args.estimator.clone()]);
    settings.rollouts = args.rollouts;
    settings.gaussian.steps = Some(args.train_steps);
    settings.cdsb.dsm_steps = Some(args.train_steps);
    settings.cdsb.bridge_stages = Some(0);
    settings.cdsb.head_steps = Some(args.head_steps);
    let note = format!(
        "Default architecture and sampling steps of the {} kind; weights trained {} steps ({} head steps, no bridge stages), which does not change the cost per sampled transition.",
        args.estimator, args.train_steps, args.head_steps
    );
    let service = args.service.service().await?;
    let result = speed_check(&service, &task, &settings, args.horizon, args.target_s, args.sampler_steps, note).await?;
    service.shutdown().await?;
    eprintln!(
        "{} {}: {} rollouts × H = {} in {:.1} s ({:.0} transitions/s, mean length {:.1}); projected {:.1} s for the full {} × {} (target {:.0} s)",
        result.task, result.estimator, result.rollouts, result.horizon, result.server_wall_s, result.transitions_per_s, result.mean_episode_length,
        result.projected_full_s, result.rollouts, result.horizon, result.target_s
    );
    write_json(&args.out, &result)
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    runtime.block_on(async move {
        match cli.command {
            Command::Run(a) => run(*a).await,
            Command::Report(a) => report(a),
            Command::Generate(a) => generate(a),
            Command::Speed(a) => speed(a).await,
        }
    })
}
