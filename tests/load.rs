//! Load on one service over loopback: concurrent evaluations, uploads and `WatchJob` streams,
//! then all of them gone. Every call succeeds or is `RESOURCE_EXHAUSTED`, no lease is lost, and
//! the tasks (and, run alone, the memory) come back to where they were.
//!
//! The figures of RELIABILITY.md ("Load") come from the ignored test:
//! `cargo test --test integration load::figures -- --ignored --nocapture`.

use std::time::{Duration, Instant};

use ope_integration_tests as common;
use ope_proto::v1 as pb;
use tonic::Code;

/// Uploads sent at once.
const UPLOADS: usize = 20;
/// `WatchJob` streams held open at once, spread over `CONNECTIONS` connections.
const WATCHES: usize = 500;
const CONNECTIONS: usize = 10;

/// What one load run saw.
struct Figures {
    baseline_rss: u64,
    peak_rss: u64,
    after_rss: u64,
    trimmed_rss: u64,
    baseline_tasks: usize,
    peak_tasks: usize,
    after_tasks: usize,
    upload_bytes: usize,
    evaluations: (usize, usize),
    uploads: (usize, usize),
    get_dataset_ms: Vec<f64>,
    elapsed: Duration,
}

/// A memory figure of this process from `/proc/self/status`, in bytes.
fn status_bytes(field: &str) -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").expect("/proc/self/status");
    let line = status.lines().find(|l| l.starts_with(field)).unwrap_or_else(|| panic!("{field}"));
    line.split_whitespace().nth(1).unwrap().parse::<u64>().unwrap() * 1024
}

/// The resident memory of this process (`VmRSS`): anonymous memory and mapped file pages.
fn rss() -> u64 {
    status_bytes("VmRSS:")
}

/// The anonymous part of the resident memory (`RssAnon`): the heap, which a spilled upload's
/// bytes do not weigh on.
fn anonymous_rss() -> u64 {
    status_bytes("RssAnon:")
}

fn tasks() -> usize {
    tokio::runtime::Handle::current().metrics().num_alive_tasks()
}

fn tiny_gaussian(dataset_id: i64, steps: u32, report_every: u32) -> pb::CreateTrainingJobRequest {
    let mut job = common::gaussian_job(dataset_id, steps, 0);
    if let Some(pb::create_training_job_request::Hyperparameters::Gaussian(h)) = &mut job.hyperparameters {
        h.hidden_sizes = vec![8];
        h.batch_size = Some(16);
        h.eval_every = Some(report_every);
        h.checkpoint_every = Some(report_every);
    }
    job
}

/// Succeeded, or refused for the load: any other code fails the test.
fn tally<T>(results: Vec<Result<T, ope_client::ClientError>>, what: &str) -> (usize, usize) {
    let mut counts = (0, 0);
    for result in results {
        match result {
            Ok(_) => counts.0 += 1,
            Err(e) if common::Failure::status(&e).code() == Code::ResourceExhausted => counts.1 += 1,
            Err(e) => panic!("{what}: {e}"),
        }
    }
    counts
}

/// Runs the load: `evaluations` at once (the default limits run 2 and queue 16), uploads of
/// `upload_episodes` episodes each.
async fn load(evaluations: usize, upload_episodes: usize) -> Figures {
    let service = common::start(ope_service::Limits::default(), Some(common::fast_worker("load"))).await;
    let client = service.client().clone();
    let small = client.upload_mcap("small", "", &common::mcap_bytes(&common::demo_dataset(20, 1))).await.unwrap();
    let model = client.train(tiny_gaussian(small.id, 100, 50), |_| {}).await.expect("a tiny model").model.id;
    // One job runs for the whole test (its worker heartbeats through the load; a 2 s lease),
    // one waits behind it and so never changes while it is watched.
    let running = client.create_training_job(tiny_gaussian(small.id, 10_000_000, 5_000_000)).await.unwrap();
    let queued = client.create_training_job(tiny_gaussian(small.id, 100, 50)).await.unwrap();
    let policy = ope_envs::LinearGaussian::demo_policies().targets[0].1.to_mlp().unwrap();
    let evaluation = common::request(model, "p", &policy, 20, 100, 0);
    let upload = common::mcap_bytes(&common::demo_dataset(upload_episodes, 2));

    // Warm up every path once, then take the baseline.
    common::evaluate(&client, evaluation.clone()).await.unwrap();
    client.upload_mcap("warm", "", &upload).await.unwrap();
    drop(client.training().watch_job(pb::WatchJobRequest { id: queued.id }).await.unwrap());
    tokio::time::sleep(Duration::from_millis(500)).await;
    let (baseline_rss, baseline_tasks) = (rss(), tasks());

    let start = Instant::now();
    let done = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let peaks = {
        let done = done.clone();
        tokio::spawn(async move {
            let (mut peak_rss, mut peak_tasks) = (0, 0);
            while !done.load(std::sync::atomic::Ordering::SeqCst) {
                (peak_rss, peak_tasks) = (peak_rss.max(rss()), peak_tasks.max(tasks()));
                tokio::time::sleep(Duration::from_millis(10)).await;
            }
            (peak_rss, peak_tasks)
        })
    };
    let probe = {
        // Its own connection: on the uploads' one it would wait behind their 56 MB.
        let client = ope_client::Client::connect(&format!("http://{}", service.address())).await.unwrap();
        let (done, id) = (done.clone(), small.id);
        tokio::spawn(async move {
            let mut latencies = Vec::new();
            while !done.load(std::sync::atomic::Ordering::SeqCst) {
                let sent = Instant::now();
                client.datasets().get_dataset(pb::GetDatasetRequest { id }).await.expect("GetDataset under load");
                latencies.push(sent.elapsed().as_secs_f64() * 1e3);
                tokio::time::sleep(Duration::from_millis(5)).await;
            }
            latencies
        })
    };
    let evaluations: Vec<_> = (0..evaluations)
        .map(|_| {
            let (client, request) = (client.clone(), evaluation.clone());
            tokio::spawn(async move { common::evaluate(&client, request).await.map(drop) })
        })
        .collect();
    let uploads: Vec<_> = (0..UPLOADS)
        .map(|i| {
            let (client, bytes) = (client.clone(), upload.clone());
            tokio::spawn(async move { client.upload_mcap(&format!("load-{i}"), "", &bytes).await.map(drop) })
        })
        .collect();
    let mut connections = Vec::new();
    for _ in 0..CONNECTIONS {
        connections.push(ope_client::Client::connect(&format!("http://{}", service.address())).await.unwrap());
    }
    let watches: Vec<_> = (0..WATCHES)
        .map(|i| {
            let stub = connections[i % CONNECTIONS].training();
            let id = if i % 2 == 0 { running.id } else { queued.id };
            tokio::spawn(async move {
                let mut stub = stub;
                let mut stream = stub.watch_job(pb::WatchJobRequest { id }).await.expect("WatchJob").into_inner();
                stream.message().await.expect("a first event").expect("the job's state");
                stream
            })
        })
        .collect();
    let mut streams = Vec::new();
    for w in watches {
        streams.push(w.await.unwrap());
    }
    let evaluations =
        tally(futures::future::join_all(evaluations).await.into_iter().map(Result::unwrap).collect(), "EvaluatePolicy");
    let uploads =
        tally(futures::future::join_all(uploads).await.into_iter().map(Result::unwrap).collect(), "UploadDataset");
    done.store(true, std::sync::atomic::Ordering::SeqCst);
    let (peak_rss, peak_tasks) = peaks.await.unwrap();
    let get_dataset_ms = probe.await.unwrap();
    let elapsed = start.elapsed();

    // Every caller gone: the server's tasks must end without the watched jobs changing.
    drop(streams);
    drop(connections);
    let settled = Instant::now();
    // Generous: on a 2-core machine shared with other work (CI beside a benchmark), the last
    // calls' tasks took over 10 s to end.
    while tasks() > baseline_tasks && settled.elapsed() < Duration::from_secs(30) {
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let (after_rss, after_tasks) = (rss(), tasks());
    // glibc keeps freed memory in its arenas; what it cannot hand back is what is still held.
    // SAFETY: malloc_trim only returns free pages to the system.
    unsafe { libc::malloc_trim(0) };
    let trimmed_rss = rss();

    // No lease was lost: the long job is still on its first claim, the other still waits.
    let job = |id| {
        let client = client.clone();
        async move { client.training().get_job(pb::GetJobRequest { id }).await.unwrap().into_inner() }
    };
    let (r, q) = (job(running.id).await, job(queued.id).await);
    assert_eq!((r.state(), r.attempts), (pb::JobState::Running, 1), "{r:?}");
    assert_eq!((q.state(), q.attempts), (pb::JobState::Queued, 0), "{q:?}");
    for id in [queued.id, running.id] {
        client.training().cancel_job(pb::CancelJobRequest { id }).await.unwrap();
    }
    service.shutdown().await.expect("shutdown");
    Figures {
        baseline_rss,
        peak_rss,
        after_rss,
        trimmed_rss,
        baseline_tasks,
        peak_tasks,
        after_tasks,
        upload_bytes: upload.len(),
        evaluations,
        uploads,
        get_dataset_ms,
        elapsed,
    }
}

fn check(f: &Figures) {
    assert!(f.evaluations.0 > 0 && f.uploads.0 > 0, "some calls succeed: {:?} {:?}", f.evaluations, f.uploads);
    assert!(f.peak_tasks >= f.baseline_tasks + WATCHES, "the watches ran: {} tasks at most", f.peak_tasks);
    assert!(f.after_tasks <= f.baseline_tasks, "{} tasks left of {} at the baseline", f.after_tasks, f.baseline_tasks);
}

/// The pass/fail part, small enough to run beside the other suites on a shared 2-core machine
/// (the long job keeps a core busy while the load lasts): uploads of 60 KB, 20 evaluations.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn under_load_only_resource_exhausted_and_tasks_return_to_baseline() {
    let f = load(20, 20).await;
    check(&f);
}

/// The figures: uploads of a few MB, memory measured (this process holds the service; run it
/// alone, as other tests would share the process's memory).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "measures; run alone: cargo test --test integration load::figures -- --ignored --nocapture"]
async fn figures() {
    let f = load(50, 1000).await;
    check(&f);
    let mut ms = f.get_dataset_ms.clone();
    ms.sort_by(f64::total_cmp);
    let quantile = |q: f64| ms[((ms.len() - 1) as f64 * q).round() as usize];
    let mib = |b: u64| b as f64 / (1 << 20) as f64;
    println!(
        "load: {} evaluations ({} ok, {} RESOURCE_EXHAUSTED), {UPLOADS} uploads of {:.1} MB ({} ok, {} RESOURCE_EXHAUSTED), {WATCHES} WatchJob streams over {CONNECTIONS} connections, {:.1} s",
        f.evaluations.0 + f.evaluations.1, f.evaluations.0, f.evaluations.1, f.upload_bytes as f64 / 1e6, f.uploads.0, f.uploads.1, f.elapsed.as_secs_f64()
    );
    println!(
        "RSS: baseline {:.0} MiB, peak {:.0} MiB, after {:.0} MiB ({:.0} MiB after malloc_trim); tasks: baseline {}, peak {}, after {}",
        mib(f.baseline_rss),
        mib(f.peak_rss),
        mib(f.after_rss),
        mib(f.trimmed_rss),
        f.baseline_tasks,
        f.peak_tasks,
        f.after_tasks
    );
    println!(
        "GetDataset under load: {} calls, p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms",
        ms.len(),
        quantile(0.5),
        quantile(0.99),
        ms[ms.len() - 1]
    );
    let held = f.trimmed_rss.saturating_sub(f.baseline_rss);
    assert!(held < (f.peak_rss - f.baseline_rss) / 2, "{held} bytes still held after the load");
}

/// The spill's figure: one large MCAP upload, with the peak of the process's anonymous memory
/// beside the upload's size and its decoded columns' (run alone, as for `figures`).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "measures; run alone: cargo test --test integration load::spill_figures -- --ignored --nocapture"]
async fn spill_figures() {
    use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
    use std::sync::Arc;
    let service = common::start(Default::default(), None).await;
    let client = service.client().clone();
    let dataset = common::demo_dataset(20_000, 3);
    let bytes = common::mcap_bytes(&dataset);
    let steps = dataset.len();
    // Observations, next observations, actions and rewards as f32, the log-density as f64.
    let columns = steps * ((2 * dataset.observation_dim + dataset.action_dim + 1) * 4 + 8);
    drop(dataset);
    // SAFETY: malloc_trim only returns free pages to the system.
    unsafe { libc::malloc_trim(0) };
    let (baseline_anon, baseline_rss) = (anonymous_rss(), rss());
    let (peak_anon, peak_rss, done) =
        (Arc::new(AtomicU64::new(0)), Arc::new(AtomicU64::new(0)), Arc::new(AtomicBool::new(false)));
    let sampler = {
        let (peak_anon, peak_rss, done) = (peak_anon.clone(), peak_rss.clone(), done.clone());
        std::thread::spawn(move || {
            while !done.load(Ordering::Acquire) {
                peak_anon.fetch_max(anonymous_rss(), Ordering::AcqRel);
                peak_rss.fetch_max(rss(), Ordering::AcqRel);
                std::thread::sleep(Duration::from_millis(2));
            }
        })
    };
    let started = Instant::now();
    let stored = client.upload_mcap("spilled", "", &bytes).await.expect("upload");
    let took = started.elapsed();
    done.store(true, Ordering::Release);
    sampler.join().unwrap();
    assert_eq!(stored.statistics.map(|s| s.steps as usize), Some(steps));
    let mib = |b: u64| b as f64 / (1 << 20) as f64;
    let (anon, resident) = (peak_anon.load(Ordering::Acquire), peak_rss.load(Ordering::Acquire));
    println!(
        "spill: one MCAP upload of {:.1} MiB ({steps} steps, {:.1} MiB of decoded columns) in {:.1} s; \
         anonymous memory {:.0} → peak {:.0} MiB (+{:.0}), resident {:.0} → peak {:.0} MiB (+{:.0})",
        mib(bytes.len() as u64),
        mib(columns as u64),
        took.as_secs_f64(),
        mib(baseline_anon),
        mib(anon),
        mib(anon.saturating_sub(baseline_anon)),
        mib(baseline_rss),
        mib(resident),
        mib(resident.saturating_sub(baseline_rss)),
    );
    service.shutdown().await.expect("shutdown");
}

/// One connection holds at most `max_streams_per_connection` calls at once: a call beyond them
/// waits on the client until one of the open streams ends, and then runs.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_connection_holds_at_most_its_stream_limit() {
    let limits = ope_service::Limits { max_streams_per_connection: 2, ..Default::default() };
    // No worker: the job stays queued, so its WatchJob streams stay open.
    let service = common::start(limits, None).await;
    let client = service.client().clone();
    let dataset = client.upload_mcap("s", "", &common::mcap_bytes(&common::demo_dataset(5, 1))).await.unwrap();
    let job = client.create_training_job(common::gaussian_job(dataset.id, 10, 0)).await.unwrap();
    let mut open = Vec::new();
    for _ in 0..2 {
        let mut stream =
            client.training().watch_job(pb::WatchJobRequest { id: job.id }).await.expect("watch").into_inner();
        stream.message().await.expect("first event").expect("an event");
        open.push(stream);
    }
    let get = || {
        let mut datasets = client.datasets();
        async move { datasets.get_dataset(pb::GetDatasetRequest { id: dataset.id }).await }
    };
    let waited = tokio::time::timeout(Duration::from_millis(500), get()).await;
    assert!(waited.is_err(), "a third call on the connection ran beside two open streams: {waited:?}");
    open.pop();
    let answered = tokio::time::timeout(Duration::from_secs(10), get()).await;
    assert_eq!(answered.expect("runs once a stream ended").expect("GetDataset").into_inner().id, dataset.id);
    // A graceful shutdown waits for open streams.
    drop(open);
    service.shutdown().await.expect("shutdown");
}
