//! `bridge-ope`: the service (`serve`, `worker`), an end-to-end `demo`, and client commands.

mod client;
mod demo;
mod output;

use std::{net::SocketAddr, path::PathBuf, time::Duration};

use clap::{Args, Parser, Subcommand};
use ope_service::{
    tls::{IdentityFiles, ServerTlsFiles},
    Authentication, Durability, Limits, Role, Security, ServiceConfig, StoreOptions, Tokens, WorkerConfig,
    DEFAULT_MAX_JOB_ATTEMPTS,
};
use opentelemetry::trace::TracerProvider as _;
use opentelemetry_otlp::WithExportConfig;
use opentelemetry_sdk::trace::SdkTracerProvider;
use tracing_subscriber::{layer::SubscriberExt, util::SubscriberInitExt, EnvFilter, Layer};

use crate::output::{ErrorReport, Output};

/// Off-policy evaluation as a service: learn a transition model from logged data, then estimate
/// what a new policy would return, with error bars.
#[derive(Parser)]
#[command(name = "bridge-ope", version)]
struct Cli {
    /// Log as JSON lines instead of text.
    #[arg(long, global = true, env = "OPE_LOG_JSON")]
    log_json: bool,
    /// Print the result as one JSON document on stdout (API messages in the proto3 JSON mapping,
    /// as grpcurl prints them) and an error as a JSON object on stderr; no progress bars.
    #[arg(long, global = true, env = "OPE_JSON")]
    json: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the gRPC server with an in-process training worker.
    Serve(ServeArgs),
    /// Run a training worker alone against the same database as a server.
    Worker(WorkerArgs),
    /// Start a service on a fresh database, upload a generated linear-Gaussian dataset, train,
    /// evaluate the target policies and print each estimate beside its true value.
    Demo(demo::DemoArgs),
    /// Write a linear-Gaussian dataset as MCAP (the reference environment with a known answer).
    Generate(client::GenerateArgs),
    /// Convert an NPZ or HDF5 (D4RL) file of D4RL/Minari transition arrays into an MCAP dataset.
    Convert(client::ConvertArgs),
    /// Upload a dataset: an MCAP file, or an NPZ or HDF5 (D4RL) file of D4RL/Minari transition arrays.
    Upload(client::UploadArgs),
    /// Queue a training job (and follow it with --watch).
    Train(client::TrainArgs),
    /// Follow a training job until it ends.
    Watch(client::WatchArgs),
    /// Evaluate a policy (JSON file) with a trained model.
    Evaluate(client::EvaluateArgs),
    /// Rank several policies (JSON files) in one model with common random numbers.
    EvaluateSet(client::EvaluateSetArgs),
    /// Follow a stored evaluation (one still running, e.g. after `evaluate` was interrupted)
    /// to its estimate.
    WatchEvaluation(client::EvaluationArgs),
    /// Stop a running evaluation.
    CancelEvaluation(client::EvaluationArgs),
    /// Show one evaluation with its state.
    Evaluation(client::EvaluationArgs),
    /// List evaluations with their state.
    Evaluations(client::ServerArg),
    /// Show one dataset.
    Dataset(client::DatasetArgs),
    /// List datasets.
    Datasets(client::ServerArg),
    /// Delete a dataset (refused while jobs or models use it, unless --force).
    DeleteDataset(client::DeleteDatasetArgs),
    /// Show one training job.
    Job(client::WatchArgs),
    /// List training jobs with their state.
    Jobs(client::ServerArg),
    /// Stop a queued or running training job.
    CancelJob(client::WatchArgs),
    /// Show one model with its self-check.
    Model(client::ModelArgs),
    /// List models.
    Models(client::ServerArg),
    /// Make a new bearer token: prints the token (give it to the client) and its line for the
    /// server's tokens file (which holds only the token's SHA-256 digest).
    Token(TokenArgs),
}

#[derive(Args)]
struct TokenArgs {
    /// The principal: recorded as `created_by` on what the token's calls create.
    #[arg(long)]
    name: String,
    /// What the token may do.
    #[arg(long, value_enum)]
    role: RoleArg,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum RoleArg {
    /// Get, List and Watch calls.
    Read,
    /// Also uploads, training jobs, evaluations, and deleting or cancelling one's own work.
    Write,
    /// Also deleting and cancelling anyone's work.
    Admin,
}

#[derive(Args)]
struct StoreArgs {
    /// The database: a SQLite file (created with its folder if missing), or the URL of an existing
    /// Postgres database (`postgres://user:password@host:5432/name`), which workers on several
    /// machines can share.
    #[arg(long, env = "OPE_DATABASE", default_value = "data/bridge-ope.db")]
    database: String,
    /// SQLite `synchronous`: `normal` loses nothing on a process crash, but a power loss or OS
    /// crash can lose the last acknowledged writes; `full` syncs the WAL at every commit, so
    /// acknowledged writes survive power loss too, at the cost of a disk sync per commit.
    #[arg(long, env = "OPE_SQLITE_SYNCHRONOUS", value_enum, default_value_t = SynchronousArg::Normal)]
    sqlite_synchronous: SynchronousArg,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum SynchronousArg {
    /// `synchronous=NORMAL` (WAL synced at checkpoints).
    Normal,
    /// `synchronous=FULL` (WAL synced at every commit).
    Full,
}

impl StoreArgs {
    fn options(&self) -> StoreOptions {
        let durability = match self.sqlite_synchronous {
            SynchronousArg::Normal => Durability::Normal,
            SynchronousArg::Full => Durability::Full,
        };
        StoreOptions { durability, ..Default::default() }
    }
}

#[derive(Args)]
struct WorkerArgs {
    #[command(flatten)]
    store: StoreArgs,
    /// Seconds a claimed job stays owned without a heartbeat.
    #[arg(long, env = "OPE_LEASE_SECONDS", default_value_t = 30)]
    lease_seconds: u64,
    /// Name of this worker (default: host and process id).
    #[arg(long, env = "OPE_WORKER_ID")]
    worker_id: Option<String>,
    /// Most claims of one job: a job whose lease expired this many times (its workers died or
    /// were stopped mid-job) is marked failed with the reason instead of being claimed again.
    #[arg(long, env = "OPE_MAX_JOB_ATTEMPTS", default_value_t = DEFAULT_MAX_JOB_ATTEMPTS,
          value_parser = clap::value_parser!(u32).range(1..))]
    max_job_attempts: u32,
    /// Seconds a trained model whose write finds the database busy is retried (the job's lease
    /// kept meanwhile) before the job is failed and the model lost.
    #[arg(long, env = "OPE_MODEL_STORE_PATIENCE_SECONDS", default_value_t = 600)]
    model_store_patience_seconds: u64,
    /// Serve Prometheus metrics (`GET /metrics`, text format) on this address, e.g.
    /// 127.0.0.1:9464 (an IP address and port; port 0 picks a free one). Off without it.
    #[arg(long, env = "OPE_METRICS_ADDR", value_name = "IP:PORT")]
    metrics_addr: Option<SocketAddr>,
    /// Export traces (a span per gRPC call, per training job and per evaluation) by OTLP over
    /// gRPC to this collector, e.g. http://127.0.0.1:4317; service name from OTEL_SERVICE_NAME,
    /// else bridge-ope. Off without it.
    #[arg(long, env = "OTEL_EXPORTER_OTLP_ENDPOINT", value_name = "URL")]
    otlp_endpoint: Option<String>,
}

#[derive(Args)]
struct ServeArgs {
    /// Address to listen on.
    #[arg(long, env = "OPE_LISTEN", default_value = "127.0.0.1:50051")]
    listen: SocketAddr,
    #[command(flatten)]
    worker: WorkerArgs,
    /// Do not run a worker in this process (run `bridge-ope worker` separately).
    #[arg(long, env = "OPE_NO_WORKER")]
    no_worker: bool,
    /// Largest gRPC message, in MiB.
    #[arg(long, env = "OPE_MAX_MESSAGE_MIB", default_value_t = 64)]
    max_message_mib: usize,
    /// Largest upload, in MiB: the MCAP file, or the encoded Step batches.
    #[arg(long, env = "OPE_MAX_UPLOAD_MIB", default_value_t = 2048)]
    max_upload_mib: usize,
    /// Largest dataset, in steps.
    #[arg(long, env = "OPE_MAX_DATASET_STEPS", default_value_t = 20_000_000)]
    max_dataset_steps: usize,
    /// Largest dataset, in MiB of its decoded columns (its size_bytes). Twice the default
    /// --max-upload-mib: steps that leave next_observation to the next step decode to about twice
    /// their upload, and compressed MCAP chunks to far more.
    #[arg(long, env = "OPE_MAX_DATASET_MIB", default_value_t = 4096)]
    max_dataset_mib: usize,
    /// Folder where MCAP and NPZ uploads are held while they arrive, as unnamed files (nothing is
    /// left behind): each upload in progress takes up to --max-upload-mib of its disk instead of
    /// memory (default: the system's temporary folder, $TMPDIR or /tmp).
    #[arg(long, env = "OPE_SPILL_DIR")]
    spill_dir: Option<PathBuf>,
    /// Streams (calls in progress) one client connection may hold open at once; a client opens
    /// more as earlier ones end.
    #[arg(long, env = "OPE_MAX_STREAMS_PER_CONNECTION", default_value_t = 200, value_parser = clap::value_parser!(u32).range(1..))]
    max_streams_per_connection: u32,
    /// Loaded models kept in memory for later evaluations (the least recently used is dropped
    /// beyond them, and loaded again from the database when asked for).
    #[arg(long, env = "OPE_MODEL_CACHE_SIZE", default_value_t = 16, value_parser = clap::value_parser!(u32).range(1..))]
    model_cache_size: u32,
    /// Evaluations that run at once.
    #[arg(long, env = "OPE_MAX_CONCURRENT_EVALUATIONS", default_value_t = 2)]
    max_concurrent_evaluations: usize,
    /// Evaluations that may wait for a slot; more get RESOURCE_EXHAUSTED with a retry-after hint.
    #[arg(long, env = "OPE_MAX_QUEUED_EVALUATIONS", default_value_t = 16)]
    max_queued_evaluations: usize,
    /// Threads of one evaluation's sampler (default: every core); samples do not depend on it.
    #[arg(long, env = "OPE_SAMPLER_THREADS")]
    sampler_threads: Option<usize>,
    /// Tokens file: one `NAME ROLE SHA256-DIGEST` line per bearer token (`bridge-ope token`
    /// makes them). Without it the service is open to anyone who reaches it: keep it on loopback.
    #[arg(long, env = "OPE_AUTH_TOKENS")]
    auth_tokens: Option<PathBuf>,
    /// With --auth-tokens, reflection needs a token with the read role too (it is open by default,
    /// like health).
    #[arg(long, env = "OPE_PROTECT_REFLECTION", requires = "auth_tokens")]
    protect_reflection: bool,
    /// TLS: the server's certificate chain (PEM, leaf first). With --tls-key every connection is
    /// TLS, health and reflection included; clients then use https:// URLs.
    #[arg(long, env = "OPE_TLS_CERT", requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// TLS: the private key of --tls-cert (PEM).
    #[arg(long, env = "OPE_TLS_KEY", requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// Mutual TLS: every client must present a certificate issued by this CA (PEM).
    #[arg(long, env = "OPE_TLS_CLIENT_CA", requires = "tls_cert")]
    tls_client_ca: Option<PathBuf>,
}

impl WorkerArgs {
    fn config(&self) -> WorkerConfig {
        let mut config = WorkerConfig {
            lease: Duration::from_secs(self.lease_seconds.max(1)),
            max_job_attempts: self.max_job_attempts,
            model_store_patience: Duration::from_secs(self.model_store_patience_seconds),
            ..Default::default()
        };
        config.heartbeat_interval = (config.lease / 4).max(Duration::from_millis(100));
        if let Some(id) = &self.worker_id {
            config.worker_id = id.clone();
        }
        config
    }
}

/// Logs go to stderr, filtered by `OPE_LOG` (or `RUST_LOG`); `default_level` applies otherwise.
/// With `otlp` the spans that pass the filter are also exported there; the provider returned
/// must be shut down at exit, which sends what is still batched. Call within the runtime: the
/// exporter's channel lives on it.
fn init_logging(json: bool, default_level: &str, otlp: Option<&str>) -> anyhow::Result<Option<SdkTracerProvider>> {
    let filter = EnvFilter::try_from_env("OPE_LOG")
        .or_else(|_| EnvFilter::try_from_default_env())
        .unwrap_or_else(|_| EnvFilter::new(default_level));
    let fmt = tracing_subscriber::fmt::layer().with_writer(std::io::stderr);
    let fmt = if json { fmt.json().boxed() } else { fmt.boxed() };
    let (traces, provider) = match otlp {
        Some(endpoint) => {
            let exporter = opentelemetry_otlp::SpanExporter::builder().with_tonic().with_endpoint(endpoint).build()?;
            let name = std::env::var("OTEL_SERVICE_NAME").unwrap_or_else(|_| "bridge-ope".to_string());
            let provider = SdkTracerProvider::builder()
                .with_batch_exporter(exporter)
                .with_resource(opentelemetry_sdk::Resource::builder().with_service_name(name).build())
                .build();
            let layer = tracing_opentelemetry::layer().with_tracer(provider.tracer("bridge-ope"));
            (Some(layer), Some(provider))
        }
        None => (None, None),
    };
    tracing_subscriber::registry().with(filter).with(fmt).with(traces).init();
    Ok(provider)
}

async fn shutdown_signal() {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    {
        let mut term =
            tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).expect("SIGTERM handler");
        tokio::select! { _ = ctrl_c => {}, _ = term.recv() => {} }
    }
    #[cfg(not(unix))]
    let _ = ctrl_c.await;
    tracing::info!("shutting down");
}

async fn serve(args: ServeArgs) -> anyhow::Result<()> {
    let authentication = match &args.auth_tokens {
        Some(path) => {
            let tokens = Tokens::load(path)?;
            tracing::info!(tokens = ?tokens, "authentication on");
            Some(Authentication { tokens, protect_reflection: args.protect_reflection })
        }
        None => {
            if !args.listen.ip().is_loopback() {
                tracing::warn!(listen = %args.listen, "no --auth-tokens: anyone who reaches this address can read, change and delete everything");
            }
            None
        }
    };
    let tls = match (&args.tls_cert, &args.tls_key) {
        (Some(cert), Some(key)) => {
            let files = ServerTlsFiles {
                identity: IdentityFiles { cert: cert.clone(), key: key.clone() },
                client_ca: args.tls_client_ca.clone(),
            };
            let config = ope_service::tls::server_config(&files)?;
            tracing::info!(cert = %cert.display(), client_ca = ?args.tls_client_ca, "TLS on");
            Some(config)
        }
        _ => {
            if !args.listen.ip().is_loopback() {
                tracing::warn!(listen = %args.listen, "no --tls-cert: tokens and data cross the network in clear text");
            }
            None
        }
    };
    let config = ServiceConfig {
        database: Some(args.worker.store.database.clone()),
        store: args.worker.store.options(),
        listen: args.listen,
        limits: Limits {
            max_message_bytes: args.max_message_mib << 20,
            max_upload_bytes: args.max_upload_mib << 20,
            max_dataset_steps: args.max_dataset_steps,
            max_dataset_bytes: args.max_dataset_mib << 20,
            model_cache_size: args.model_cache_size as usize,
            max_streams_per_connection: args.max_streams_per_connection,
            max_concurrent_evaluations: args.max_concurrent_evaluations,
            max_queued_evaluations: args.max_queued_evaluations,
            sampler_threads: args.sampler_threads.unwrap_or(Limits::default().sampler_threads).max(1),
            spill_dir: args.spill_dir.clone().unwrap_or_else(std::env::temp_dir),
            ..Default::default()
        },
        worker: (!args.no_worker).then(|| args.worker.config()),
        security: Security { authentication, tls },
        metrics: args.worker.metrics_addr,
        ..Default::default()
    };
    if let Some(address) = args.worker.metrics_addr {
        if !address.ip().is_loopback() {
            tracing::warn!(metrics = %address, "the metrics endpoint has no authentication: anyone who reaches it can read the counts");
        }
    }
    ope_service::serve(config, shutdown_signal()).await?;
    Ok(())
}

async fn worker(args: WorkerArgs) -> anyhow::Result<()> {
    ope_service::serve_worker(
        &args.store.database,
        args.store.options(),
        args.config(),
        args.metrics_addr,
        shutdown_signal(),
    )
    .await?;
    Ok(())
}

fn token(args: TokenArgs, out: Output) -> anyhow::Result<()> {
    let role = match args.role {
        RoleArg::Read => Role::Read,
        RoleArg::Write => Role::Write,
        RoleArg::Admin => Role::Admin,
    };
    let token = ope_service::auth::generate_token();
    let line = format!("{} {role} {}", args.name, ope_service::auth::token_digest(&token));
    // Parsing the line checks the name as the server will.
    Tokens::parse(&line, "the new line")?;
    let made =
        serde_json::json!({ "name": args.name, "role": role.to_string(), "token": token, "tokensFileLine": line });
    out.emit(&made, || {
        println!("token (for the client: OPE_TOKEN or --token): {token}");
        println!("tokens-file line (for the server's --auth-tokens file): {line}");
    })
}

/// Runs the command; an error is one line on stderr (its causes after colons, no backtrace even
/// with `RUST_BACKTRACE` set), or with `--json` a JSON object there, and an exit status that says
/// what failed ([`output::Failure`]; 2 when the command line is not understood).
fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let json = cli.json;
    match run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            let report = ErrorReport::new(&e);
            if json {
                eprintln!("{}", serde_json::to_string(&report).unwrap_or_else(|_| report.error.clone()));
            } else {
                eprintln!("Error: {}", report.error);
            }
            std::process::ExitCode::from(report.exit_status)
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    let out = if cli.json { Output::Json } else { Output::Text };
    // The service logs what it does; the demo and client commands print results and keep quiet.
    let default_level = if matches!(cli.command, Command::Serve(_) | Command::Worker(_)) { "info" } else { "warn" };
    let otlp = match &cli.command {
        Command::Serve(a) => a.worker.otlp_endpoint.clone(),
        Command::Worker(a) => a.otlp_endpoint.clone(),
        _ => None,
    };
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    let traces = {
        let _runtime = runtime.enter();
        init_logging(cli.log_json, default_level, otlp.as_deref())?
    };
    let outcome = runtime.block_on(async move {
        match cli.command {
            Command::Serve(a) => serve(a).await,
            Command::Worker(a) => worker(a).await,
            Command::Demo(a) => demo::run(a, out).await,
            Command::Generate(a) => client::generate(a, out),
            Command::Convert(a) => client::convert(a, out),
            Command::Upload(a) => client::upload(a, out).await,
            Command::Train(a) => client::train(a, out).await,
            Command::Watch(a) => client::watch(a, out).await,
            Command::Evaluate(a) => client::evaluate(a, out).await,
            Command::EvaluateSet(a) => client::evaluate_set(a, out).await,
            Command::WatchEvaluation(a) => client::watch_evaluation(a, out).await,
            Command::CancelEvaluation(a) => client::cancel_evaluation(a, out).await,
            Command::Evaluation(a) => client::evaluation(a, out).await,
            Command::Evaluations(a) => client::evaluations(a, out).await,
            Command::Dataset(a) => client::dataset(a, out).await,
            Command::Datasets(a) => client::datasets(a, out).await,
            Command::DeleteDataset(a) => client::delete_dataset(a, out).await,
            Command::Job(a) => client::job(a, out).await,
            Command::Jobs(a) => client::jobs(a, out).await,
            Command::CancelJob(a) => client::cancel_job(a, out).await,
            Command::Model(a) => client::model(a, out).await,
            Command::Models(a) => client::models(a, out).await,
            Command::Token(a) => token(a, out),
        }
    });
    if let Some(provider) = traces {
        if let Err(e) = provider.shutdown() {
            eprintln!("Error: the last traces could not be exported: {e}");
        }
    }
    outcome
}

#[cfg(test)]
mod tests {
    use clap::{CommandFactory, Parser};

    use super::Cli;

    #[test]
    fn metrics_are_off_by_default_and_the_address_is_checked() {
        let parse = |args: &[&str]| Cli::try_parse_from([&["bridge-ope"], args].concat());
        let metrics_of = |args: &[&str]| match parse(args).unwrap().command {
            super::Command::Serve(serve) => serve.worker.metrics_addr,
            super::Command::Worker(worker) => worker.metrics_addr,
            _ => unreachable!(),
        };
        // (The default holds unless the environment sets OPE_METRICS_ADDR.)
        if std::env::var_os("OPE_METRICS_ADDR").is_none() {
            assert_eq!(metrics_of(&["serve"]), None);
            assert_eq!(metrics_of(&["worker"]), None);
        }
        let address = "127.0.0.1:9464".parse().ok();
        assert_eq!(metrics_of(&["serve", "--metrics-addr", "127.0.0.1:9464"]), address);
        assert_eq!(metrics_of(&["worker", "--metrics-addr", "127.0.0.1:9464"]), address);
        for bad in ["localhost", "9464", "127.0.0.1", "127.0.0.1:99999", "host:9464"] {
            let err = parse(&["serve", "--metrics-addr", bad]).err().unwrap_or_else(|| panic!("{bad} accepted"));
            let message = err.to_string();
            assert!(message.contains("--metrics-addr") && message.contains(bad), "{message}");
        }
    }

    #[test]
    fn tls_flags_parse_and_a_certificate_needs_its_key() {
        Cli::command().debug_assert();
        let parses = |args: &[&str]| Cli::try_parse_from([&["bridge-ope"], args].concat()).is_ok();
        assert!(parses(&["serve", "--tls-cert", "s.pem", "--tls-key", "s.key", "--tls-client-ca", "ca.pem"]));
        let client = ["--tls-ca", "ca.pem", "--tls-cert", "c.pem", "--tls-key", "c.key", "--tls-domain", "ope"];
        assert!(parses(&[&["datasets", "--server", "https://ope:50051"], &client[..]].concat()));
        for incomplete in [
            &["serve", "--tls-cert", "s.pem"][..],
            &["serve", "--tls-key", "s.key"],
            &["serve", "--tls-client-ca", "ca.pem"],
            &["models", "--tls-cert", "c.pem"],
            &["models", "--tls-key", "c.key"],
        ] {
            assert!(!parses(incomplete), "{incomplete:?} should be refused");
        }
    }
}
