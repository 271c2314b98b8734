//! Kill -9: `bridge-ope serve --no-worker` and `bridge-ope worker`, real processes on one SQLite
//! file, are killed with SIGKILL at seeded random points of uploads, training and evaluations,
//! and restarted. After each kill `PRAGMA integrity_check` and `foreign_key_check` are clean;
//! the request is retried with the same `request_id` and must return what an acknowledged first
//! attempt created, bit-exact, and create nothing twice. At the end every job has succeeded with
//! exactly one model, bit-identical to an uninterrupted run's (training resumes exactly), and
//! every acknowledged dataset and evaluation is still there.
//!
//! Kill points are drawn from a fixed seed; `KILL9_SEED=n` draws others:
//! `KILL9_SEED=5 cargo test -p bridge-ope --test processes kill9 -- --nocapture`.

use std::{
    collections::{BTreeMap, BTreeSet},
    path::PathBuf,
    time::{Duration, Instant},
};

use ope_client::Client;
use ope_core::Dataset;
use ope_envs::LinearGaussian;
use ope_proto::v1::{self as pb, upload_dataset_request::Payload};
use ope_store::{JobId, JobProgress, JobState, ModelId, Store};
use rand::{rngs::StdRng, Rng, SeedableRng};

use crate::process::{Process, STUCK};
use sqlx::{sqlite::SqliteConnectOptions, ConnectOptions};
use tokio_stream::wrappers::ReceiverStream;

const DEFAULT_SEED: u64 = 9;

/// Uploads killed: in the stream, while the server decodes and commits, once it logged the commit,
/// just after the acknowledgement.
const UPLOAD_KILLS: usize = 10;
/// Training runs killed: the worker before a checkpoint, after one, at completion; the server
/// (alone or with the worker) meanwhile.
const TRAINING_KILLS: usize = 12;
/// Evaluations killed: while rollouts stream, and just after the estimate.
const EVALUATION_KILLS: usize = 6;

/// Episodes of 50 steps per upload.
const UPLOAD_EPISODES: usize = 40;
/// Bytes of MCAP per upload message: a few dozen messages per upload to kill between.
const UPLOAD_CHUNK: usize = 2048;
const TRAINING_STEPS: u64 = 600;
const REPORT_EVERY: u64 = 10;
const CHECKPOINT_EVERY: u64 = 100;
const TRAINING_SEED: u64 = 7;
const ROLLOUTS: u32 = 4000;
const ROLLOUT_BATCH: u32 = 100;
const HORIZON: u32 = 30;

/// How often the test looks at the database while it waits for a kill point.
const POLL: Duration = Duration::from_millis(2);

/// The server and the worker on one database, and the test's own view of that database for what
/// the API does not show (stored dataset columns, checkpoints, model weights).
struct Cluster {
    server: Option<Process>,
    worker: Option<Process>,
    client: Option<Client>,
    store: Store,
    database: PathBuf,
    starts: usize,
    // Last, so that the folder is removed after the processes are gone.
    dir: tempfile::TempDir,
}

impl Cluster {
    async fn new() -> Cluster {
        let dir = tempfile::tempdir().expect("temporary folder");
        let database = dir.path().join("bridge-ope.db");
        let store = Store::open(&database.to_string_lossy(), Default::default()).await.expect("open the database");
        Cluster { server: None, worker: None, client: None, store, database, starts: 0, dir }
    }

    fn log(&mut self, name: &str) -> PathBuf {
        self.starts += 1;
        self.dir.path().join(format!("{:02}-{name}.log", self.starts))
    }

    async fn start_server(&mut self) {
        let log = self.log("serve");
        let database = self.database.to_string_lossy().into_owned();
        let args = ["serve", "--no-worker", "--listen", "127.0.0.1:0", "--database", &database];
        let mut server = Process::spawn(&args, log);
        let url = format!("http://{}", server.served_address().await);
        let client = Client::connect(&url).await.unwrap_or_else(|e| panic!("connect to {url}: {e}"));
        client.list_datasets().await.expect("the restarted server answers");
        self.server = Some(server);
        self.client = Some(client);
    }

    fn start_worker(&mut self) {
        let log = self.log("worker");
        let database = self.database.to_string_lossy().into_owned();
        // A new name per start, as a new process would have; a dead worker's job is claimed again
        // one second after its last heartbeat, and is never given up for its many deaths here.
        let name = format!("worker-{}", self.starts);
        let args = [
            "worker",
            "--database",
            &database,
            "--worker-id",
            &name,
            "--lease-seconds",
            "1",
            "--max-job-attempts",
            "1000",
        ];
        self.worker = Some(Process::spawn(&args, log));
    }

    fn kill_server(&mut self) {
        self.client = None;
        drop(self.server.take().expect("a server to kill"));
    }

    fn kill_worker(&mut self) {
        drop(self.worker.take().expect("a worker to kill"));
    }

    /// How many lines with this message the running server logged.
    fn server_logged(&self, message: &str) -> usize {
        let server = self.server.as_ref().expect("a running server");
        server.logged().iter().filter(|fields| fields["message"] == message).count()
    }

    fn client(&self) -> &Client {
        self.client.as_ref().expect("a running server")
    }

    /// What `PRAGMA integrity_check` and `PRAGMA foreign_key_check` find; empty when the file is sound.
    async fn integrity_problems(&self) -> Vec<String> {
        let mut connection =
            SqliteConnectOptions::new().filename(&self.database).connect().await.expect("connect for the check");
        let mut problems: Vec<String> = sqlx::query_scalar("PRAGMA integrity_check")
            .fetch_all(&mut connection)
            .await
            .expect("integrity_check")
            .into_iter()
            .filter(|line: &String| line != "ok")
            .collect();
        let dangling: Vec<(String, i64)> = sqlx::query_as("SELECT \"table\", rowid FROM pragma_foreign_key_check")
            .fetch_all(&mut connection)
            .await
            .expect("foreign_key_check");
        problems.extend(dangling.into_iter().map(|(table, row)| format!("{table} row {row} refers to a missing row")));
        problems
    }
}

/// What was killed, where it stood at the kill, and what was lost.
#[derive(Default)]
struct Tally {
    kills: BTreeMap<&'static str, usize>,
    outcomes: BTreeMap<(&'static str, &'static str), usize>,
    losses: Vec<String>,
}

impl Tally {
    fn kill(&mut self, phase: &'static str, outcome: &'static str, detail: String) {
        *self.kills.entry(phase).or_default() += 1;
        *self.outcomes.entry((phase, outcome)).or_default() += 1;
        eprintln!("kill {:2} [{phase}] {outcome}: {detail}", self.kills.values().sum::<usize>());
    }

    fn lose(&mut self, what: String) {
        eprintln!("LOSS: {what}");
        self.losses.push(what);
    }

    async fn check_integrity(&mut self, cluster: &Cluster, after: &str) {
        for problem in cluster.integrity_problems().await {
            self.lose(format!("after {after}: {problem}"));
        }
    }
}

fn demo_dataset(episodes: usize, seed: u64) -> Dataset {
    let mut behavior = LinearGaussian::demo_policies().behavior.to_mlp().expect("behaviour policy");
    ope_envs::generate_dataset(&LinearGaussian::demo(), &mut behavior, episodes, seed).expect("generate")
}

/// Every stored value of a dataset as bytes, floats by their bits: equal fingerprints are
/// bit-exact equal datasets.
fn fingerprint(d: &Dataset) -> Vec<u8> {
    let mut bytes = Vec::new();
    for n in [d.observation_dim, d.action_dim].into_iter().chain(d.episode_offsets.iter().copied()) {
        bytes.extend((n as u64).to_le_bytes());
    }
    for column in [&d.observations, &d.actions, &d.rewards, &d.next_observations] {
        bytes.extend(column.iter().flat_map(|v| v.to_bits().to_le_bytes()));
    }
    bytes.extend(d.terminals.iter().chain(&d.truncations).map(|&b| u8::from(b)));
    bytes.extend(d.behavior_log_probs.iter().flatten().flat_map(|v| v.to_bits().to_le_bytes()));
    for id in &d.episode_ids {
        bytes.extend(id.len().to_le_bytes());
        bytes.extend(id.as_bytes());
    }
    bytes
}

/// An upload as the client sends it: a header with the request id, then the MCAP file in chunks.
struct Upload {
    name: String,
    dataset: Dataset,
    messages: Vec<pb::UploadDatasetRequest>,
}

impl Upload {
    fn new(name: &str, episodes: usize, seed: u64) -> Upload {
        let dataset = demo_dataset(episodes, seed);
        let bytes = ope_client::mcap_bytes(&dataset, &BTreeMap::new()).expect("write MCAP");
        let header = Payload::Header(pb::DatasetHeader {
            name: name.to_string(),
            format: pb::DatasetFormat::Mcap as i32,
            request_id: name.to_string(),
            ..Default::default()
        });
        let chunks = bytes.chunks(UPLOAD_CHUNK).map(|c| Payload::McapChunk(c.to_vec()));
        let messages = std::iter::once(header).chain(chunks).map(|p| pb::UploadDatasetRequest { payload: Some(p) });
        Upload { name: name.to_string(), dataset, messages: messages.collect() }
    }
}

/// Where an upload is killed, relative to what the client sees of it.
#[derive(Debug, Clone, Copy)]
enum UploadKill {
    /// After the client handed this many messages (of the header and the chunks) to the stream.
    InStream(usize),
    /// This long after the end of the stream: the server decodes and commits meanwhile.
    AtCommit(Duration),
    /// As soon as the server logged the dataset as stored: committed, the answer on its way.
    WhenStored,
    /// This long after the acknowledgement arrived.
    AfterAck(Duration),
}

/// Runs an upload, killing the server at `kill` (never with `None`); returns the acknowledgement,
/// if the client got one, and the time from the end of the stream to it.
async fn upload(cluster: &mut Cluster, upload: &Upload, kill: Option<UploadKill>) -> (Option<pb::Dataset>, Duration) {
    // One message in flight: a send returns once the transport took the one before, so the
    // count of sends is the position in the stream.
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    let stored_before = cluster.server_logged("dataset stored");
    let mut datasets = cluster.client().datasets();
    let call = tokio::spawn(async move { datasets.upload_dataset(ReceiverStream::new(rx)).await });
    let sent = match kill {
        Some(UploadKill::InStream(messages)) => messages,
        _ => upload.messages.len(),
    };
    for message in &upload.messages[..sent] {
        tx.send(message.clone()).await.expect("the upload call takes the stream");
    }
    if let Some(UploadKill::InStream(_)) = kill {
        cluster.kill_server();
    }
    drop(tx);
    let ended = Instant::now();
    match kill {
        Some(UploadKill::AtCommit(delay)) => {
            tokio::time::sleep(delay).await;
            cluster.kill_server();
        }
        Some(UploadKill::WhenStored) => {
            while !call.is_finished() && cluster.server_logged("dataset stored") == stored_before {
                tokio::time::sleep(Duration::from_micros(200)).await;
            }
            cluster.kill_server();
        }
        _ => {}
    }
    let answer = call.await.expect("the upload task");
    let took = ended.elapsed();
    if let Some(UploadKill::AfterAck(delay)) = kill {
        tokio::time::sleep(delay).await;
        cluster.kill_server();
    }
    match answer {
        Ok(dataset) => (Some(dataset.into_inner()), took),
        Err(status) if kill.is_some() => {
            eprintln!("      upload {} answered {:?}: {}", upload.name, status.code(), status.message());
            (None, took)
        }
        Err(status) => panic!("upload {} failed: {status}", upload.name),
    }
}

/// After a kill and a restart: the retried upload returns the acknowledged dataset, if any; it
/// is stored once, and its columns are what was sent. Returns the dataset and how long the
/// retry's commit took (from the end of its stream to its acknowledgement).
async fn check_upload(
    cluster: &mut Cluster,
    tally: &mut Tally,
    sent: &Upload,
    acknowledged: Option<&pb::Dataset>,
) -> (i64, Duration) {
    let (retried, commit) = upload(cluster, sent, None).await;
    let retried = retried.expect("an undisturbed upload is acknowledged");
    if let Some(first) = acknowledged {
        if retried.id != first.id {
            tally.lose(format!(
                "upload {} was acknowledged as dataset {}, its retry stored dataset {}",
                sent.name, first.id, retried.id
            ));
        }
    }
    let copies = stored_copies(cluster, &sent.name).await;
    if copies != 1 {
        tally.lose(format!("upload {} is stored {copies} times", sent.name));
    }
    check_dataset_bits(cluster, tally, sent, retried.id).await;
    (retried.id, commit)
}

async fn stored_copies(cluster: &Cluster, name: &str) -> usize {
    cluster.client().list_datasets().await.expect("list datasets").iter().filter(|d| d.name == name).count()
}

async fn check_dataset_bits(cluster: &Cluster, tally: &mut Tally, sent: &Upload, id: i64) {
    match cluster.store.load_dataset(ope_store::DatasetId(id)).await {
        Ok(stored) if fingerprint(&stored) == fingerprint(&sent.dataset) => {}
        Ok(_) => tally.lose(format!("dataset {id} ({}) differs from what was uploaded", sent.name)),
        Err(e) => tally.lose(format!("dataset {id} ({}) cannot be loaded: {e}", sent.name)),
    }
}

fn training_request(dataset_id: i64, request_id: &str) -> pb::CreateTrainingJobRequest {
    pb::CreateTrainingJobRequest {
        dataset_id,
        kind: pb::ModelKind::Gaussian as i32,
        hyperparameters: Some(pb::create_training_job_request::Hyperparameters::Gaussian(
            pb::GaussianHyperparameters {
                hidden_sizes: vec![32, 32],
                steps: Some(TRAINING_STEPS as u32),
                batch_size: Some(64),
                eval_every: Some(REPORT_EVERY as u32),
                checkpoint_every: Some(CHECKPOINT_EVERY as u32),
                ..Default::default()
            },
        )),
        // The same seed for every job: each must end with the same model as an uninterrupted run.
        seed: TRAINING_SEED,
        request_id: request_id.to_string(),
        ..Default::default()
    }
}

/// A job as the database holds it: the test reads it there, as the server may be down.
#[derive(Debug, Clone, Copy)]
struct JobView {
    state: JobState,
    attempts: u32,
    /// The step of the latest progress report.
    step: u64,
    /// The step of the stored checkpoint.
    checkpoint: Option<u64>,
}

async fn view(store: &Store, job: i64) -> JobView {
    let record = store.get_job(JobId(job)).await.expect("read the job");
    let progress = record.progress_json.as_deref().map(|j| serde_json::from_str::<JobProgress>(j).expect("progress"));
    let checkpoint = store.latest_checkpoint(JobId(job)).await.expect("read the checkpoint").map(|c| c.step);
    JobView { state: record.state, attempts: record.attempts, step: progress.map_or(0, |p| p.step), checkpoint }
}

/// Waits until `reached` holds for the job or it has ended (then the kill point comes late).
async fn wait_for(store: &Store, job: i64, what: &str, reached: impl Fn(&JobView) -> bool) -> JobView {
    let deadline = Instant::now() + STUCK;
    loop {
        let seen = view(store, job).await;
        if reached(&seen) || seen.state.is_terminal() {
            return seen;
        }
        assert!(Instant::now() < deadline, "job {job} stuck waiting for {what}: {seen:?}");
        tokio::time::sleep(POLL).await;
    }
}

/// Where a training run is killed, relative to its progress reports and stored checkpoints.
#[derive(Debug, Clone, Copy)]
enum TrainingKill {
    /// The worker, once a report at or past this step (between two checkpoints) is stored.
    WorkerBeforeCheckpoint(u64),
    /// The worker, this many reports after the checkpoint at this step was stored.
    WorkerAfterCheckpoint { checkpoint: u64, reports: u64 },
    /// The worker, at the last report (it stores the model next) or once the job succeeded.
    WorkerAtCompletion { succeeded: bool },
    /// The server at this step, and the worker with it or not (then it trains on).
    Server { step: u64, with_worker: bool },
}

impl TrainingKill {
    fn draw(index: usize, rng: &mut StdRng) -> TrainingKill {
        let checkpoints = TRAINING_STEPS / CHECKPOINT_EVERY;
        let between = |rng: &mut StdRng| {
            let reports_between = CHECKPOINT_EVERY / REPORT_EVERY;
            rng.random_range(0..checkpoints) * CHECKPOINT_EVERY + rng.random_range(1..reports_between) * REPORT_EVERY
        };
        match index % 4 {
            0 => TrainingKill::WorkerBeforeCheckpoint(between(rng)),
            1 => TrainingKill::WorkerAfterCheckpoint {
                checkpoint: rng.random_range(1..checkpoints) * CHECKPOINT_EVERY,
                reports: rng.random_range(0..3),
            },
            // The two ends of storing the model, in turn.
            2 => TrainingKill::WorkerAtCompletion { succeeded: index % 8 == 6 },
            _ => TrainingKill::Server { step: between(rng), with_worker: index % 8 == 7 },
        }
    }
}

/// Where a job stood when its worker was killed, as the database shows it.
fn stood(at_kill: &JobView) -> &'static str {
    match (at_kill.state, at_kill.checkpoint) {
        (JobState::Succeeded, _) => "worker, after the model was stored",
        _ if at_kill.step >= TRAINING_STEPS => "worker, storing the model",
        (_, None) => "worker, before the first checkpoint",
        (_, Some(step)) if step == at_kill.step => "worker, just after a checkpoint",
        _ => "worker, between checkpoints",
    }
}

/// A job killed by the test; a later attempt must resume from the checkpoint stored at the kill.
struct KilledJob {
    job: i64,
    attempts: u32,
    checkpoint: Option<u64>,
}

/// What an evaluation answered.
#[derive(Debug, Clone, PartialEq)]
struct Answer {
    evaluation_id: i64,
    value: f64,
    standard_error: f64,
}

fn evaluation_request(model_id: i64, request_id: &str) -> pb::EvaluatePolicyRequest {
    let (name, target) = LinearGaussian::demo_policies().targets.swap_remove(0);
    pb::EvaluatePolicyRequest {
        model_id,
        policy: Some(ope_client::policy_message(name, &target.to_mlp().expect("target policy"))),
        horizon: HORIZON,
        gamma: 1.0,
        rollouts: ROLLOUTS,
        batch_size: ROLLOUT_BATCH,
        seed: 3,
        confidence_level: 0.95,
        request_id: request_id.to_string(),
        ..Default::default()
    }
}

/// Where an evaluation is killed, relative to its stream.
#[derive(Debug, Clone, Copy)]
enum EvaluationKill {
    /// After this many progress messages.
    InStream(usize),
    /// As soon as the estimate arrived.
    AfterEstimate,
}

/// Runs an evaluation, killing the server at `kill` (never with `None`); returns the answer, if
/// the client got one, and the progress messages it saw.
async fn evaluate(
    cluster: &mut Cluster,
    request: pb::EvaluatePolicyRequest,
    kill: Option<EvaluationKill>,
) -> (Option<Answer>, usize) {
    let mut stream = cluster.client().evaluation().evaluate_policy(request).await.expect("EvaluatePolicy").into_inner();
    let mut progress = 0;
    let mut answer = None;
    loop {
        if matches!(kill, Some(EvaluationKill::InStream(at)) if at == progress) {
            cluster.kill_server();
            break;
        }
        match stream.message().await {
            Ok(Some(message)) => match message.event {
                Some(pb::evaluate_policy_response::Event::Progress(_)) => progress += 1,
                Some(pb::evaluate_policy_response::Event::Estimate(estimate)) => {
                    answer = Some(Answer {
                        evaluation_id: message.evaluation_id,
                        value: estimate.value,
                        standard_error: estimate.standard_error,
                    });
                    if kill.is_some() {
                        cluster.kill_server();
                    }
                    break;
                }
                Some(pb::evaluate_policy_response::Event::PolicySet(_)) => panic!("not a policy set"),
                None => {}
            },
            Ok(None) => panic!("the evaluation stream ended without an estimate"),
            Err(status) => panic!("the evaluation failed: {status}"),
        }
    }
    (answer, progress)
}

/// The stored evaluations in `state`.
async fn stored_evaluations(cluster: &Cluster, state: pb::EvaluationState) -> BTreeSet<i64> {
    let page = pb::ListEvaluationsRequest { page_size: 1000, ..Default::default() };
    let listed = cluster.client().evaluation().list_evaluations(page).await.expect("list evaluations");
    listed.into_inner().evaluations.iter().filter(|e| e.state == state as i32).map(|e| e.id).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn acknowledged_work_survives_kill_9_at_random_points() {
    let seed = std::env::var("KILL9_SEED").ok().map_or(DEFAULT_SEED, |s| s.parse().expect("KILL9_SEED is a number"));
    let mut rng = StdRng::seed_from_u64(seed);
    let started = Instant::now();
    let mut tally = Tally::default();
    let mut cluster = Cluster::new().await;
    cluster.start_server().await;
    cluster.start_worker();
    eprintln!("kill -9 with seed {seed}, database {}", cluster.database.display());

    // 1. Uploads, all of one size. An undisturbed one first: the training data, and how long a
    // commit takes here (the fastest one seen bounds the window of a kill at commit).
    let training_data = Upload::new("kill9-training", UPLOAD_EPISODES, 1);
    let (reference, mut commit_window) = upload(&mut cluster, &training_data, None).await;
    let reference = reference.expect("the undisturbed upload is acknowledged");
    check_dataset_bits(&cluster, &mut tally, &training_data, reference.id).await;
    let mut uploads = vec![(training_data, reference.id)];
    for i in 0..UPLOAD_KILLS {
        let sent = Upload::new(&format!("kill9-upload-{i}"), UPLOAD_EPISODES, 100 + i as u64);
        let kill = match i % 5 {
            0 => UploadKill::InStream(rng.random_range(1..sent.messages.len())),
            1 | 2 => UploadKill::AtCommit(commit_window.mul_f64(rng.random_range(0.0..1.0))),
            3 => UploadKill::WhenStored,
            _ => UploadKill::AfterAck(commit_window.mul_f64(rng.random_range(0.0..1.0))),
        };
        let (acknowledged, _) = upload(&mut cluster, &sent, Some(kill)).await;
        tally.check_integrity(&cluster, &format!("killing upload {i}")).await;
        cluster.start_server().await;
        let outcome = match (&acknowledged, stored_copies(&cluster, &sent.name).await) {
            (Some(_), _) => "acknowledged",
            (None, 0) => "not stored",
            (None, _) => "stored, not acknowledged",
        };
        let (of, acknowledged_as) = (sent.messages.len(), acknowledged.as_ref().map(|d| d.id));
        tally.kill("upload", outcome, format!("{kill:?} of {of} messages; acknowledged as {acknowledged_as:?}"));
        let (id, commit) = check_upload(&mut cluster, &mut tally, &sent, acknowledged.as_ref()).await;
        commit_window = commit_window.min(commit);
        uploads.push((sent, id));
    }
    let mut phases = vec![("uploads", started.elapsed())];

    // 2. Training. An undisturbed job first: the model every killed job must end with.
    let reference_request = training_request(reference.id, "kill9-train-reference");
    let reference_job = cluster.client().create_training_job(reference_request).await.expect("queue");
    let done = cluster.client().watch_job(reference_job.id, |_| {}).await.expect("watch the reference job");
    let reference_model = ope_client::model_of(&done).expect("the reference job succeeded");
    let reference_weights = cluster.store.load_model_weights(ModelId(reference_model)).await.expect("weights");
    let mut jobs = vec![reference_job.id];
    let mut killed = Vec::new();
    for i in 0..TRAINING_KILLS {
        let kill = TrainingKill::draw(i, &mut rng);
        let request = training_request(reference.id, &format!("kill9-train-{i}"));
        let job = cluster.client().create_training_job(request.clone()).await.expect("queue a job").id;
        jobs.push(job);
        let store = &cluster.store;
        let seen = match kill {
            TrainingKill::WorkerBeforeCheckpoint(step) | TrainingKill::Server { step, .. } => {
                wait_for(store, job, "a report", |v| v.step >= step).await
            }
            TrainingKill::WorkerAfterCheckpoint { checkpoint, reports } => {
                let at = wait_for(store, job, "a checkpoint", |v| v.checkpoint >= Some(checkpoint)).await;
                let target = at.checkpoint.unwrap_or(0) + reports * REPORT_EVERY;
                wait_for(store, job, "reports after the checkpoint", |v| v.step >= target).await
            }
            TrainingKill::WorkerAtCompletion { succeeded: false } => {
                wait_for(store, job, "the last report", |v| v.step >= TRAINING_STEPS).await
            }
            TrainingKill::WorkerAtCompletion { succeeded: true } => {
                wait_for(store, job, "success", |v| v.state == JobState::Succeeded).await
            }
        };
        let (server, worker) = match kill {
            TrainingKill::Server { with_worker, .. } => (true, with_worker),
            _ => (false, true),
        };
        if server {
            cluster.kill_server();
        }
        if worker {
            cluster.kill_worker();
        }
        // What was stored when it died: a later attempt must not start from before it.
        let at_kill = view(&cluster.store, job).await;
        let outcome = match (server, worker) {
            (true, true) => "server and worker together",
            (true, false) => "server, while the worker trains",
            _ => stood(&at_kill),
        };
        tally.kill("training", outcome, format!("job {job} {kill:?}; seen {seen:?}, at the kill {at_kill:?}"));
        tally.check_integrity(&cluster, &format!("killing in job {job}")).await;
        if server {
            cluster.start_server().await;
            // A client that lost the answer asks again: it must get the same job, not a second.
            let again = cluster.client().create_training_job(request).await.expect("queue the job again").id;
            if again != job {
                tally.lose(format!("job {job} was queued again as job {again} after the server's kill"));
            }
        }
        if worker {
            killed.push(KilledJob { job, attempts: at_kill.attempts, checkpoint: at_kill.checkpoint });
            cluster.start_worker();
        }
    }
    // Every job ends, once, with the uninterrupted run's model; resumed ones from where they died.
    for &job in &jobs {
        let Ok(done) = tokio::time::timeout(STUCK, cluster.client().watch_job(job, |_| {})).await else {
            tally.lose(format!("job {job} did not end within {STUCK:?}: {:?}", view(&cluster.store, job).await));
            continue;
        };
        match ope_client::model_of(&done.expect("watch a job to its end")) {
            Ok(model) => match cluster.store.load_model_weights(ModelId(model)).await {
                Ok(weights) if weights == reference_weights => {}
                Ok(_) => tally.lose(format!("job {job}'s model {model} differs from the uninterrupted run's")),
                Err(e) => tally.lose(format!("job {job}'s model {model} has no weights: {e}")),
            },
            Err(e) => tally.lose(format!("job {job} did not succeed: {e}")),
        }
    }
    let mut models_of: BTreeMap<i64, Vec<i64>> = BTreeMap::new();
    for model in cluster.client().list_models().await.expect("list models") {
        models_of.entry(model.job_id).or_default().push(model.id);
    }
    for &job in &jobs {
        let models = models_of.remove(&job).unwrap_or_default();
        if models.len() != 1 {
            tally.lose(format!("job {job} has {} models: {models:?}", models.len()));
        }
    }
    for k in &killed {
        let done = cluster.client().training().get_job(pb::GetJobRequest { id: k.job }).await.expect("get job");
        let done = done.into_inner();
        let resumed_from = match done.model_id {
            Some(id) => {
                let model = cluster.client().training().get_model(pb::GetModelRequest { id }).await.expect("model");
                let metrics: serde_json::Value =
                    serde_json::from_str(&model.into_inner().metrics_json).expect("metrics");
                metrics["resumed_from_step"].as_u64()
            }
            None => None,
        };
        // Only an attempt after the kill resumes; a job whose model was stored just before it did not.
        if done.attempts > k.attempts && resumed_from < k.checkpoint {
            tally.lose(format!(
                "job {} resumed from step {resumed_from:?}, its checkpoint was at {:?}",
                k.job, k.checkpoint
            ));
        }
    }
    phases.push(("training", started.elapsed()));

    // 3. Evaluations. An undisturbed one first: the answer every retried one must give.
    let (first, progress_messages) =
        evaluate(&mut cluster, evaluation_request(reference_model, "kill9-eval-reference"), None).await;
    let reference_answer = first.expect("the reference evaluation answers");
    assert!(progress_messages >= 2, "{progress_messages} progress messages leave nothing to kill between");
    let mut evaluations = BTreeSet::from([reference_answer.evaluation_id]);
    let mut abandoned = BTreeSet::new();
    for i in 0..EVALUATION_KILLS {
        let kill = match i % 2 {
            0 => EvaluationKill::InStream(rng.random_range(1..progress_messages)),
            _ => EvaluationKill::AfterEstimate,
        };
        let request = evaluation_request(reference_model, &format!("kill9-eval-{i}"));
        let (acknowledged, seen) = evaluate(&mut cluster, request.clone(), Some(kill)).await;
        tally.check_integrity(&cluster, &format!("killing evaluation {i}")).await;
        cluster.start_server().await;
        // Every accepted evaluation is stored at once; the server runs ahead of its client, so one
        // killed in its stream may have succeeded, and otherwise the restart marks it failed.
        let succeeded = stored_evaluations(&cluster, pb::EvaluationState::Succeeded).await;
        let failed = stored_evaluations(&cluster, pb::EvaluationState::Failed).await;
        let outcome = match (&acknowledged, succeeded.len() > evaluations.len()) {
            (Some(_), _) => "after the estimate",
            (None, true) => "in the stream, already succeeded",
            (None, false) => "in the stream, marked failed by the restart",
        };
        if outcome.ends_with("restart") && failed.len() != abandoned.len() + 1 {
            tally.lose(format!("evaluation {i} killed while it ran: failed {failed:?}, before {abandoned:?}"));
        }
        abandoned = failed;
        if !stored_evaluations(&cluster, pb::EvaluationState::Running).await.is_empty() {
            tally.lose(format!("evaluation {i}: a restarted server lists evaluations as running"));
        }
        let detail =
            format!("{kill:?} of {progress_messages} progress messages; seen {seen}, answered {acknowledged:?}");
        tally.kill("evaluation", outcome, detail);
        let (retried, _) = evaluate(&mut cluster, request, None).await;
        let retried = retried.expect("the retried evaluation answers");
        match &acknowledged {
            Some(first) if *first != retried => {
                tally.lose(format!("evaluation {i} answered {first:?}, its retry {retried:?}"))
            }
            _ => {}
        }
        if (retried.value, retried.standard_error) != (reference_answer.value, reference_answer.standard_error) {
            tally.lose(format!("evaluation {i} estimates {retried:?}, the undisturbed one {reference_answer:?}"));
        }
        evaluations.insert(retried.evaluation_id);
    }
    phases.push(("evaluations", started.elapsed()));

    // 4. After every kill: every acknowledged dataset still bit-exact, nothing stored twice.
    for (sent, id) in &uploads {
        check_dataset_bits(&cluster, &mut tally, sent, *id).await;
    }
    let page = pb::ListJobsRequest { page_size: 1000, ..Default::default() };
    let queued = cluster.client().training().list_jobs(page).await.expect("list jobs").into_inner().jobs.len();
    if queued != jobs.len() {
        tally.lose(format!("{queued} jobs queued for {} distinct requests", jobs.len()));
    }
    let datasets = cluster.client().list_datasets().await.expect("list datasets").len();
    if datasets != uploads.len() {
        tally.lose(format!("{datasets} datasets stored for {} distinct uploads", uploads.len()));
    }
    let stored = stored_evaluations(&cluster, pb::EvaluationState::Succeeded).await;
    if stored != evaluations {
        tally.lose(format!("evaluations succeeded {stored:?}, answered {evaluations:?}"));
    }
    for id in &abandoned {
        let request = pb::GetEvaluationRequest { id: *id };
        let failed = cluster.client().evaluation().get_evaluation(request).await.expect("get evaluation").into_inner();
        if !failed.error.contains("the server stopped") {
            tally.lose(format!("evaluation {id} was abandoned by a killed server, and says {:?}", failed.error));
        }
    }
    tally.check_integrity(&cluster, "the last kill").await;

    let total: usize = tally.kills.values().sum();
    for ((phase, outcome), count) in &tally.outcomes {
        eprintln!("{count:3} × [{phase}] {outcome}");
    }
    let ends: Vec<String> = phases.iter().map(|(phase, at)| format!("{phase} {:.1} s", at.as_secs_f64())).collect();
    eprintln!(
        "kill -9, seed {seed}: {total} kill points {:?}, {} losses, {:.1} s (phases end at {})",
        tally.kills,
        tally.losses.len(),
        started.elapsed().as_secs_f64(),
        ends.join(", ")
    );
    assert!(total >= 20, "{total} kill points");
    assert!(tally.losses.is_empty(), "losses after kill -9:\n{}", tally.losses.join("\n"));
}
