//! The Prometheus endpoint of the real service: calls counted by method and code, the latency
//! histogram, what evaluations and training did, scraped over HTTP and parsed.

pub(crate) mod scrape {
    use std::{collections::BTreeMap, net::SocketAddr, time::Duration};

    use tokio::io::{AsyncReadExt, AsyncWriteExt};

    /// One scrape: the value of every sample, by name and labels (`name{a="x",b="y"}` with the
    /// labels in the order the exposition wrote them).
    pub struct Samples(pub BTreeMap<String, f64>);

    impl Samples {
        /// The value of `name` with exactly `labels` (in any order), if present.
        pub fn get(&self, name: &str, labels: &[(&str, &str)]) -> Option<f64> {
            let mut wanted: Vec<String> = labels.iter().map(|(k, v)| format!("{k}=\"{v}\"")).collect();
            wanted.sort();
            self.0.iter().find_map(|(key, value)| {
                let (sample, rest) = key.split_once('{').unwrap_or((key.as_str(), "}"));
                if sample != name {
                    return None;
                }
                let mut have: Vec<String> =
                    rest.trim_end_matches('}').split(',').filter(|l| !l.is_empty()).map(str::to_string).collect();
                have.sort();
                (have == wanted).then_some(*value)
            })
        }

        pub fn value(&self, name: &str, labels: &[(&str, &str)]) -> f64 {
            self.get(name, labels).unwrap_or_else(|| panic!("no sample {name} {labels:?} in\n{}", self.dump()))
        }

        fn dump(&self) -> String {
            self.0.iter().map(|(k, v)| format!("{k} {v}\n")).collect()
        }
    }

    /// Parses the text format: comments skipped, every other line `name{labels} value`.
    pub fn parse(body: &str) -> Samples {
        let mut samples = BTreeMap::new();
        for line in body.lines().filter(|l| !l.is_empty() && !l.starts_with('#')) {
            let (key, value) = line.rsplit_once(' ').unwrap_or_else(|| panic!("not a sample line: {line:?}"));
            let value = match value {
                "+Inf" => f64::INFINITY,
                v => v.parse().unwrap_or_else(|_| panic!("not a number in {line:?}")),
            };
            assert!(samples.insert(key.to_string(), value).is_none(), "sample {key} twice");
        }
        Samples(samples)
    }

    /// `GET /metrics` over HTTP/1.1: the status line, the headers and the body.
    pub async fn get(address: SocketAddr, path: &str) -> (String, String, String) {
        let mut stream = tokio::net::TcpStream::connect(address).await.expect("connect to the metrics endpoint");
        let request = format!("GET {path} HTTP/1.1\r\nHost: {address}\r\nConnection: close\r\n\r\n");
        stream.write_all(request.as_bytes()).await.unwrap();
        let mut response = String::new();
        stream.read_to_string(&mut response).await.unwrap();
        let (head, body) = response.split_once("\r\n\r\n").expect("an HTTP response");
        let (status, headers) = head.split_once("\r\n").unwrap_or((head, ""));
        (status.to_string(), headers.to_ascii_lowercase(), body.to_string())
    }

    pub async fn metrics(address: SocketAddr) -> Samples {
        let (status, headers, body) = get(address, "/metrics").await;
        assert_eq!(status, "HTTP/1.1 200 OK");
        assert!(headers.contains("content-type: text/plain; version=0.0.4"), "{headers}");
        parse(&body)
    }

    /// Scrapes until `ready` holds (a streaming call is counted when its trailers leave the
    /// server, just after the client has read its last message), at most 10 s.
    pub async fn until(address: SocketAddr, ready: impl Fn(&Samples) -> bool) -> Samples {
        for _ in 0..200 {
            let samples = metrics(address).await;
            if ready(&samples) {
                return samples;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        let last = metrics(address).await;
        panic!("the metrics never got there:\n{}", last.dump());
    }
}

use std::net::SocketAddr;

use ope_integration_tests as common;
use ope_proto::v1 as pb;
use ope_service::{Limits, ServiceConfig, ServiceError};
use scrape::Samples;
use tonic::Code;

const HANDLED: &str = "ope_grpc_server_handled_total";
const SECONDS: &str = "ope_grpc_server_handling_seconds";

fn call<'a>(service: &'a str, method: &'a str, kind: &'a str, code: &'a str) -> [(&'a str, &'a str); 4] {
    [("grpc_service", service), ("grpc_method", method), ("grpc_type", kind), ("grpc_code", code)]
}

fn with_le<'a>(labels: &[(&'a str, &'a str)], le: &'a str) -> Vec<(&'a str, &'a str)> {
    let mut all = labels.to_vec();
    all.push(("le", le));
    all
}

/// The histogram of `labels` holds `n` observations: its count, its +Inf bucket, and buckets
/// that never decrease.
fn assert_histogram(samples: &Samples, labels: &[(&str, &str)], n: f64) {
    assert_eq!(samples.value(&format!("{SECONDS}_count"), labels), n, "{labels:?}");
    assert_eq!(samples.value(&format!("{SECONDS}_bucket"), &with_le(labels, "+Inf")), n, "{labels:?}");
    let sum = samples.value(&format!("{SECONDS}_sum"), labels);
    assert!(sum > 0.0 && sum.is_finite(), "{labels:?}: sum {sum}");
    let mut previous = 0.0;
    for le in ["0.001", "0.01", "0.1", "1", "10", "60", "3600"] {
        let bucket = samples.value(&format!("{SECONDS}_bucket"), &with_le(labels, le));
        assert!(bucket >= previous && bucket <= n, "{labels:?} le={le}: {bucket} after {previous}");
        previous = bucket;
    }
}

fn metrics_config() -> ServiceConfig {
    ServiceConfig {
        metrics: Some(SocketAddr::from(([127, 0, 0, 1], 0))),
        worker: Some(common::fast_worker("metrics-worker")),
        ..Default::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn calls_evaluations_training_and_the_store_are_counted_and_scraped() {
    let service = ope_service::start(metrics_config()).await.expect("start");
    let address = service.metrics_address().expect("metrics were asked for");
    assert_ne!(address.port(), 0);
    let client = service.client();

    // Before any call of the API: nothing counted for it, every job state at zero.
    let fresh = scrape::metrics(address).await;
    let list_ok = call("ope.v1.DatasetService", "ListDatasets", "unary", "OK");
    assert_eq!(fresh.get(HANDLED, &list_ok), None);
    for state in ["queued", "running", "succeeded", "failed", "cancelled"] {
        assert_eq!(fresh.value("ope_jobs", &[("state", state)]), 0.0, "{state}");
    }

    // Unary: two that succeed (status in the trailers), one refused with INVALID_ARGUMENT
    // (a trailers-only response: the status is in the headers).
    client.list_datasets().await.unwrap();
    client.list_datasets().await.unwrap();
    let bad_token = pb::ListDatasetsRequest { page_size: 0, page_token: "not-a-token".into() };
    let refused = client.datasets().list_datasets(bad_token).await.unwrap_err();
    assert_eq!(refused.code(), Code::InvalidArgument);
    // Server streaming, refused before any message (trailers-only).
    let no_policy = pb::EvaluatePolicyRequest { model_id: 1, horizon: 5, ..Default::default() };
    let mut stream = client.evaluation().evaluate_policy(no_policy).await;
    if let Ok(response) = &mut stream {
        // tonic may hand the error over as the stream's first item instead.
        let first = response.get_mut().message().await;
        assert_eq!(first.unwrap_err().code(), Code::InvalidArgument);
    } else {
        assert_eq!(stream.unwrap_err().code(), Code::InvalidArgument);
    }

    // A dataset, a small model, an evaluation through it.
    let dataset = common::demo_dataset(30, 11);
    let uploaded = client.upload_mcap("lg", "", &common::mcap_bytes(&dataset)).await.unwrap();
    let trained = client.train(common::gaussian_job(uploaded.id, 60, 3), |_| {}).await.expect("train");
    let policy = ope_envs::LinearGaussian::demo_policies().targets[0].1.to_mlp().unwrap();
    let (rollouts, horizon) = (96, 7);
    // Without the behaviour check, so that the counters hold this target's rollouts alone.
    let request = pb::EvaluatePolicyRequest {
        include_model_error: Some(false),
        ..common::request(trained.model.id, "target", &policy, horizon, rollouts, 5)
    };
    let (_, estimate, _) = common::evaluate(client, request).await.expect("evaluate");

    let evaluate_ok = call("ope.v1.EvaluationService", "EvaluatePolicy", "server_stream", "OK");
    let watch_ok = call("ope.v1.TrainingService", "WatchJob", "server_stream", "OK");
    let samples = scrape::until(address, |s| {
        s.get(HANDLED, &evaluate_ok) == Some(1.0)
            && s.get(HANDLED, &watch_ok) == Some(1.0)
            && s.get("ope_jobs", &[("state", "succeeded")]) == Some(1.0)
    })
    .await;

    // Calls by method and code, and their latency histograms.
    let list_refused = call("ope.v1.DatasetService", "ListDatasets", "unary", "INVALID_ARGUMENT");
    let evaluate_refused = call("ope.v1.EvaluationService", "EvaluatePolicy", "server_stream", "INVALID_ARGUMENT");
    let upload_ok = call("ope.v1.DatasetService", "UploadDataset", "client_stream", "OK");
    for (labels, n) in [(&list_ok, 2.0), (&list_refused, 1.0), (&evaluate_refused, 1.0), (&evaluate_ok, 1.0)] {
        assert_eq!(samples.value(HANDLED, labels), n, "{labels:?}");
        assert_histogram(&samples, labels, n);
    }
    assert_eq!(samples.value(HANDLED, &upload_ok), 1.0);
    assert_eq!(samples.value(HANDLED, &call("ope.v1.TrainingService", "CreateTrainingJob", "unary", "OK")), 1.0);
    assert_eq!(samples.value(HANDLED, &call("ope.v1.TrainingService", "GetModel", "unary", "OK")), 1.0);
    assert_eq!(samples.get(HANDLED, &call("ope.v1.DatasetService", "ListDatasets", "unary", "NOT_FOUND")), None);
    // The stream's latency spans the whole evaluation; the service timed it too.
    let stream_seconds = samples.value(&format!("{SECONDS}_sum"), &evaluate_ok);
    assert!(stream_seconds >= estimate.wall_time_seconds * 0.5, "{stream_seconds} vs {}", estimate.wall_time_seconds);

    // What the evaluation did: its rollouts, and one sampled transition per rollout step.
    assert_eq!(estimate.rollouts, u64::from(rollouts));
    assert_eq!(samples.value("ope_evaluation_rollouts_total", &[]), f64::from(rollouts));
    let transitions = (estimate.mean_episode_length * f64::from(rollouts)).round();
    assert!(transitions > 0.0 && transitions <= f64::from(rollouts * horizon));
    assert_eq!(samples.value("ope_evaluation_transitions_total", &[]), transitions);
    assert_eq!(samples.value("ope_evaluations_running", &[]), 0.0);
    assert_eq!(samples.value("ope_evaluations_waiting", &[]), 0.0);

    // Training: the model's own count of examples, steps as reported, the job's end and state.
    let model_metrics: serde_json::Value = serde_json::from_str(&trained.model.metrics_json).unwrap();
    let examples = model_metrics["training_examples"].as_u64().expect("training_examples");
    assert!(examples > 0);
    assert_eq!(samples.value("ope_training_examples_total", &[]), examples as f64);
    // Reported at eval_every (100) and at the end: all 60 steps, the last ones included even
    // when the trainer returns before the worker has read its report.
    assert_eq!(samples.value("ope_training_steps_total", &[]), 60.0);
    assert_eq!(samples.value("ope_worker_jobs_ended_total", &[("outcome", "succeeded")]), 1.0);
    for (state, n) in [("queued", 0.0), ("running", 0.0), ("succeeded", 1.0), ("failed", 0.0), ("cancelled", 0.0)] {
        assert_eq!(samples.value("ope_jobs", &[("state", state)]), n, "{state}");
    }

    // Store latency, by operation.
    let store = "ope_store_operation_duration_seconds";
    assert_eq!(samples.value(&format!("{store}_count"), &[("operation", "insert_dataset")]), 1.0);
    assert_eq!(samples.value(&format!("{store}_count"), &[("operation", "complete_job")]), 1.0);
    assert!(samples.value(&format!("{store}_count"), &[("operation", "claim_job")]) >= 1.0);
    assert!(samples.value(&format!("{store}_count"), &[("operation", "job_counts")]) >= 1.0);
    assert!(samples.value(&format!("{store}_sum"), &[("operation", "insert_dataset")]) > 0.0);

    // Only /metrics is served.
    let (status, _, _) = scrape::get(address, "/").await;
    assert!(status.starts_with("HTTP/1.1 404"), "{status}");

    service.shutdown().await.unwrap();
    assert!(tokio::net::TcpStream::connect(address).await.is_err(), "the endpoint closes with the service");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_the_client_drops_is_cancelled_and_services_count_apart() {
    let config = ServiceConfig { worker: None, ..metrics_config() };
    let service = ope_service::start(config).await.expect("start");
    let other = ope_service::start(metrics_config()).await.expect("start a second service");
    let address = service.metrics_address().unwrap();
    let client = service.client();
    let uploaded = client.upload_mcap("lg", "", &common::mcap_bytes(&common::demo_dataset(10, 1))).await.unwrap();
    // Without a worker the job stays queued and its watch stream stays open until dropped.
    let job = client.create_training_job(common::gaussian_job(uploaded.id, 50, 0)).await.unwrap();
    let mut watch = client.training().watch_job(pb::WatchJobRequest { id: job.id }).await.unwrap().into_inner();
    let first = watch.message().await.unwrap().expect("the current state");
    assert_eq!(first.job.unwrap().state(), pb::JobState::Queued);
    let queued = scrape::metrics(address).await;
    assert_eq!(queued.value("ope_jobs", &[("state", "queued")]), 1.0);
    let watch_cancelled = call("ope.v1.TrainingService", "WatchJob", "server_stream", "CANCELLED");
    assert_eq!(queued.get(HANDLED, &watch_cancelled), None, "the stream is still open");
    drop(watch);
    let samples = scrape::until(address, |s| s.get(HANDLED, &watch_cancelled) == Some(1.0)).await;
    assert_histogram(&samples, &watch_cancelled, 1.0);

    // The second service in this process counted none of it.
    let elsewhere = scrape::metrics(other.metrics_address().unwrap()).await;
    let upload_ok = call("ope.v1.DatasetService", "UploadDataset", "client_stream", "OK");
    assert_eq!(samples.value(HANDLED, &upload_ok), 1.0);
    assert_eq!(elsewhere.get(HANDLED, &upload_ok), None);
    assert_eq!(elsewhere.value("ope_jobs", &[("state", "queued")]), 0.0);
}

#[tokio::test]
async fn metrics_are_off_by_default() {
    assert_eq!(ServiceConfig::default().metrics, None);
    let service = common::start(Limits::default(), None).await;
    assert_eq!(service.metrics_address(), None);
    service.shutdown().await.unwrap();
}

#[tokio::test]
async fn a_metrics_address_that_cannot_be_bound_stops_the_start() {
    let taken = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let address = taken.local_addr().unwrap();
    let config = ServiceConfig { metrics: Some(address), worker: None, ..Default::default() };
    let err = ope_service::start(config).await.err().expect("the address is in use");
    assert!(matches!(err, ServiceError::Metrics(_)), "{err:?}");
    let message = err.to_string();
    assert!(message.starts_with(&format!("binding the metrics endpoint {address}: ")), "{message}");
}
