//! Malformed requests get the right status and a message that says what was wrong and where,
//! and nothing already stored is lost or changed.

use ope_integration_tests::{self as common, assert_status};
use ope_proto::v1 as pb;
use ope_service::Limits;
use tonic::Code;

fn step(episode: &str, t: u32, obs: Vec<f32>, reward: f32) -> pb::Step {
    pb::Step {
        episode_id: episode.to_string(),
        t,
        next_observation: obs.iter().map(|x| x + 1.0).collect(),
        observation: obs,
        action: vec![0.5],
        reward,
        terminal: false,
        truncated: false,
        behavior_log_prob: None,
    }
}

/// An MCAP file whose only channel carries another schema.
fn foreign_mcap() -> Vec<u8> {
    let mut out = std::io::Cursor::new(Vec::new());
    {
        let mut writer = mcap::Writer::new(&mut out).expect("writer");
        let schema = writer.add_schema("foo.Bar", "protobuf", b"not a descriptor").expect("schema");
        let channel = writer.add_channel(schema, "/other", "protobuf", &Default::default()).expect("channel");
        writer
            .write_to_known_channel(
                &mcap::records::MessageHeader { channel_id: channel, sequence: 0, log_time: 0, publish_time: 0 },
                b"\x08\x01",
            )
            .expect("message");
        writer.finish().expect("finish");
    }
    out.into_inner()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_uploads_are_rejected_and_leave_stored_data_intact() {
    let service = common::start_with_worker().await;
    let dataset = common::demo_dataset(20, 1);
    let bytes = common::mcap_bytes(&dataset);
    let good = service.client().upload_mcap("good", "", &bytes).await.expect("valid upload");

    // Truncated and corrupt MCAP files.
    assert_status(
        service.client().upload_mcap("cut", "", &bytes[..bytes.len() / 2]).await,
        Code::InvalidArgument,
        &["MCAP"],
    );
    let mut flipped = bytes.clone();
    for b in &mut flipped[200..260] {
        *b ^= 0x5a;
    }
    assert_status(service.client().upload_mcap("flipped", "", &flipped).await, Code::InvalidArgument, &[]);
    assert_status(
        service.client().upload_mcap("foreign", "", &foreign_mcap()).await,
        Code::InvalidArgument,
        &["ope.v1.Step"],
    );

    // Step streams: dimensions, NaN, contiguity, emptiness.
    let mismatched = vec![step("0", 0, vec![0.0, 0.0], 1.0), step("0", 1, vec![0.0, 0.0, 0.0], 1.0)];
    assert_status(
        service.client().upload_steps("dims", "", mismatched).await,
        Code::InvalidArgument,
        &["step 1", "observation"],
    );
    let nan = vec![step("0", 0, vec![0.0, 0.0], 1.0), step("0", 1, vec![0.0, 0.0], f32::NAN)];
    assert_status(service.client().upload_steps("nan", "", nan).await, Code::InvalidArgument, &["step 1", "reward"]);
    let gap = vec![step("0", 0, vec![0.0, 0.0], 1.0), step("0", 2, vec![0.0, 0.0], 1.0)];
    assert_status(service.client().upload_steps("gap", "", gap).await, Code::InvalidArgument, &["t=1", "t=2"]);
    assert_status(service.client().upload_steps("empty", "", vec![]).await, Code::InvalidArgument, &["empty"]);
    let no_header =
        vec![pb::UploadDatasetRequest { payload: Some(pb::upload_dataset_request::Payload::McapChunk(bytes.clone())) }];
    assert_status(
        service.client().datasets().upload_dataset(tokio_stream::iter(no_header)).await,
        Code::InvalidArgument,
        &["header"],
    );

    // Lookups and paging.
    assert_status(
        service.client().datasets().get_dataset(pb::GetDatasetRequest { id: 999 }).await,
        Code::NotFound,
        &["999"],
    );
    assert_status(
        service
            .client()
            .datasets()
            .list_datasets(pb::ListDatasetsRequest { page_size: 10, page_token: "garbage".into() })
            .await,
        Code::InvalidArgument,
        &["page_token"],
    );

    // Only the good dataset exists, unchanged.
    let listed =
        service.client().datasets().list_datasets(pb::ListDatasetsRequest::default()).await.expect("list").into_inner();
    assert_eq!(listed.datasets.len(), 1);
    let again =
        service.client().datasets().get_dataset(pb::GetDatasetRequest { id: good.id }).await.expect("get").into_inner();
    assert_eq!(again, good);

    // Training requests.
    assert_status(
        service.client().training().create_training_job(common::gaussian_job(999, 10, 0)).await,
        Code::NotFound,
        &["999"],
    );
    let mut bad_fraction = common::gaussian_job(good.id, 10, 0);
    bad_fraction.validation_fraction = Some(0.9);
    assert_status(
        service.client().training().create_training_job(bad_fraction).await,
        Code::InvalidArgument,
        &["validation_fraction"],
    );
    let mut zero_width = common::gaussian_job(good.id, 10, 0);
    if let Some(pb::create_training_job_request::Hyperparameters::Gaussian(h)) = &mut zero_width.hyperparameters {
        h.hidden_sizes = vec![0];
    }
    assert_status(
        service.client().training().create_training_job(zero_width).await,
        Code::InvalidArgument,
        &["hidden_sizes[0]"],
    );
    let mut no_kind = common::gaussian_job(good.id, 10, 0);
    no_kind.kind = 0;
    assert_status(service.client().training().create_training_job(no_kind).await, Code::InvalidArgument, &["kind"]);

    // A real (tiny) model for the evaluation cases.
    let job = service
        .client()
        .training()
        .create_training_job(common::gaussian_job(good.id, 50, 0))
        .await
        .expect("job")
        .into_inner();
    let done = common::watch(service.client(), job.id).await.pop().expect("final job");
    let model_id = done.model_id.expect("model");
    let policy = ope_envs::LinearGaussian::demo_policies().targets[0].1.to_mlp().unwrap();
    let ok = common::request(model_id, "p", &policy, 10, 100, 0);

    let mut r = ok.clone();
    r.model_id = 12345;
    assert_status(common::evaluate(service.client(), r).await, Code::NotFound, &["12345"]);
    let mut r = ok.clone();
    r.horizon = 0;
    assert_status(common::evaluate(service.client(), r).await, Code::InvalidArgument, &["horizon"]);
    let mut r = ok.clone();
    r.rollouts = 1;
    assert_status(common::evaluate(service.client(), r).await, Code::InvalidArgument, &["rollouts"]);
    let mut r = ok.clone();
    r.gamma = 1.5;
    assert_status(common::evaluate(service.client(), r).await, Code::InvalidArgument, &["gamma"]);
    let mut r = ok.clone();
    r.start_states = Some(pb::StartStates { observations: vec![0.0, 0.0, 0.0] });
    assert_status(common::evaluate(service.client(), r).await, Code::InvalidArgument, &["start_states"]);
    let wide = ope_core::MlpPolicy::linear(
        vec![0.0; 3],
        vec![1.0; 3],
        vec![vec![0.1; 3]],
        vec![0.0],
        vec![0.1],
        vec![-1.0],
        vec![1.0],
    )
    .unwrap();
    assert_status(
        common::evaluate(service.client(), common::request(model_id, "wide", &wide, 10, 100, 0)).await,
        Code::InvalidArgument,
        &["3 observation"],
    );
    let mut r = ok.clone();
    r.policy = None;
    assert_status(common::evaluate(service.client(), r).await, Code::InvalidArgument, &["policy"]);
    assert!(common::evaluate(service.client(), ok).await.is_ok(), "the unmodified request works");

    // Deleting a dataset that a model refers to needs force; without it nothing changes.
    assert_status(
        service.client().datasets().delete_dataset(pb::DeleteDatasetRequest { id: good.id, force: false }).await,
        Code::FailedPrecondition,
        &[],
    );
    assert_eq!(
        service
            .client()
            .datasets()
            .get_dataset(pb::GetDatasetRequest { id: good.id })
            .await
            .expect("still there")
            .into_inner(),
        good
    );
    assert!(service.client().training().get_model(pb::GetModelRequest { id: model_id }).await.is_ok());
    service
        .client()
        .datasets()
        .delete_dataset(pb::DeleteDatasetRequest { id: good.id, force: true })
        .await
        .expect("forced delete");
    assert_status(
        service.client().training().get_model(pb::GetModelRequest { id: model_id }).await,
        Code::NotFound,
        &[],
    );
    service.shutdown().await.expect("shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn configured_limits_give_resource_exhausted() {
    let limits = Limits { max_upload_bytes: 4096, max_dataset_steps: 30, ..Default::default() };
    let service = common::start(limits, None).await;
    let bytes = common::mcap_bytes(&common::demo_dataset(20, 1));
    assert_status(service.client().upload_mcap("big", "", &bytes).await, Code::ResourceExhausted, &["4096"]);
    let steps: Vec<pb::Step> = (0..40).map(|t| step("0", t, vec![0.0, 0.0], 0.0)).collect();
    assert_status(service.client().upload_steps("long", "", steps).await, Code::ResourceExhausted, &["30"]);
    service.shutdown().await.expect("shutdown");
}

/// `n` steps of one episode, each `width` observation values wide.
fn wide_steps(episode: &str, n: u32, width: usize) -> Vec<pb::Step> {
    (0..n).map(|t| step(episode, t, vec![0.25; width], 0.0)).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn uploads_are_bounded_by_their_bytes_and_by_their_decoded_size() {
    const UPLOAD: usize = 64 << 10;
    const DECODED: usize = 48 << 10;
    let limits = Limits { max_upload_bytes: UPLOAD, max_dataset_bytes: DECODED, ..Default::default() };
    let service = common::start(limits, None).await;
    let client = service.client();
    let small = wide_steps("0", 10, 2);
    let good = client.upload_steps("good", "", small.clone()).await.expect("a small upload");
    let before = common::stored_rows(&service).await;

    // A zstd MCAP file of 200 wide constant steps: a few KiB on the wire, 6.5 MB decoded.
    let mut builder = ope_ingest::StepsBuilder::new(usize::MAX);
    for s in wide_steps("0", 200, 4096) {
        builder.push(s).unwrap();
    }
    let bytes = common::mcap_bytes(&builder.finish().unwrap());
    assert!(bytes.len() < UPLOAD / 4, "the file has {} bytes", bytes.len());
    let decoded_limit = format!("past the limit of {DECODED} bytes (--max-dataset-mib)");
    assert_status(
        client.upload_mcap("zstd", "", &bytes).await,
        Code::ResourceExhausted,
        &["would grow the dataset's decoded columns to", &decoded_limit],
    );
    // Steps that leave next_observation to the next step decode to about twice what was sent.
    let mut halves = wide_steps("0", 200, 64);
    for s in &mut halves {
        s.next_observation.clear();
    }
    let sent: usize = halves.iter().map(prost::Message::encoded_len).sum();
    assert!(sent < UPLOAD, "{sent} bytes sent");
    assert_status(
        client.upload_steps("halves", "", halves).await,
        Code::ResourceExhausted,
        &["would grow the dataset's decoded columns to", &decoded_limit],
    );
    // A Step stream counts against --max-upload-mib: each step repeats a 1000-byte episode id,
    // 100 KB sent for 4 KB of columns.
    assert_status(
        client.upload_steps("ids", "", wide_steps(&"e".repeat(1000), 100, 2)).await,
        Code::ResourceExhausted,
        &["the upload reached", &format!("past the limit of {UPLOAD} bytes (--max-upload-mib)")],
    );
    assert_eq!(common::stored_rows(&service).await, before, "a refused upload stores nothing");
    common::reads_work(client).await;
    service.shutdown().await.expect("shutdown");

    // The bound is the size the store reports, to the byte.
    let at = |max_dataset_bytes: u64| Limits { max_dataset_bytes: max_dataset_bytes as usize, ..Default::default() };
    let exact = common::start(at(good.size_bytes), None).await;
    let stored = exact.client().upload_steps("exact", "", small.clone()).await.expect("exactly at the bound");
    assert_eq!(stored.size_bytes, good.size_bytes);
    let under = common::start(at(good.size_bytes - 1), None).await;
    let needle = format!("to {} bytes, past the limit of {} bytes", good.size_bytes, good.size_bytes - 1);
    assert_status(under.client().upload_steps("over", "", small).await, Code::ResourceExhausted, &[&needle]);
    assert!(under.client().list_datasets().await.unwrap().is_empty());
}

/// A TCP relay to `target` for one connection: forwards both ways and counts the bytes sent up
/// until `cut` fires, then closes both sockets, as a client's network failing mid-call would.
async fn relay(
    target: std::net::SocketAddr,
) -> (std::net::SocketAddr, std::sync::Arc<std::sync::atomic::AtomicUsize>, tokio::sync::oneshot::Sender<()>) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let address = listener.local_addr().unwrap();
    let up = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let (cut, mut cut_heard) = tokio::sync::oneshot::channel::<()>();
    let counted = up.clone();
    tokio::spawn(async move {
        let (client, _) = listener.accept().await.unwrap();
        let server = tokio::net::TcpStream::connect(target).await.unwrap();
        let (mut client_read, mut client_write) = client.into_split();
        let (mut server_read, mut server_write) = server.into_split();
        let upward = async {
            let mut buffer = vec![0u8; 16 << 10];
            loop {
                let n = client_read.read(&mut buffer).await.unwrap_or(0);
                if n == 0 || server_write.write_all(&buffer[..n]).await.is_err() {
                    break;
                }
                counted.fetch_add(n, std::sync::atomic::Ordering::SeqCst);
            }
        };
        let downward = async {
            let _ = tokio::io::copy(&mut server_read, &mut client_write).await;
        };
        tokio::select! {
            _ = &mut cut_heard => {}
            _ = async { tokio::join!(upward, downward) } => {}
        }
    });
    (address, up, cut)
}

/// The log lines of the tasks of this thread.
#[derive(Clone, Default)]
struct Logs(std::sync::Arc<std::sync::Mutex<Vec<u8>>>);

impl std::io::Write for Logs {
    fn write(&mut self, bytes: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(bytes);
        Ok(bytes.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl tracing_subscriber::fmt::MakeWriter<'_> for Logs {
    type Writer = Logs;

    fn make_writer(&self) -> Logs {
        self.clone()
    }
}

// One thread, so that the thread's log subscriber hears the server's tasks too.
#[tokio::test(flavor = "current_thread")]
async fn an_upload_cut_mid_stream_is_cancelled_logged_and_stores_nothing() {
    use std::sync::atomic::Ordering;

    use prost::Message as _;
    use tracing_subscriber::util::SubscriberInitExt;

    use pb::upload_dataset_request::Payload;
    let logs = Logs::default();
    let _heard = tracing_subscriber::fmt().with_writer(logs.clone()).with_ansi(false).finish().set_default();
    let config = ope_service::ServiceConfig {
        metrics: Some(std::net::SocketAddr::from(([127, 0, 0, 1], 0))),
        worker: None,
        ..Default::default()
    };
    let service = ope_service::start(config).await.expect("start");
    let dataset = common::demo_dataset(200, 1);
    service.client().upload_mcap("good", "", &common::mcap_bytes(&dataset)).await.expect("a whole upload");
    let before = common::stored_rows(&service).await;

    let mcap = common::mcap_bytes(&dataset);
    let steps = ope_ingest::steps_from_dataset(&dataset);
    let bodies = [
        (pb::DatasetFormat::Mcap, mcap.chunks(4096).map(|c| Payload::McapChunk(c.to_vec())).collect::<Vec<_>>()),
        (
            pb::DatasetFormat::Steps,
            steps.chunks(100).map(|c| Payload::Steps(pb::StepBatch { steps: c.to_vec() })).collect(),
        ),
    ];
    for (cuts, (format, body)) in bodies.into_iter().enumerate() {
        let (address, sent_up, cut) = relay(service.address()).await;
        let client = ope_client::Client::connect(&format!("http://{address}")).await.unwrap();
        let (send, receive) = tokio::sync::mpsc::channel(body.len() + 1);
        let mut stub = client.datasets();
        let call =
            tokio::spawn(
                async move { stub.upload_dataset(tokio_stream::wrappers::ReceiverStream::new(receive)).await },
            );
        let header = pb::DatasetHeader { name: "cut".into(), format: format as i32, ..Default::default() };
        let half = &body[..body.len() / 2];
        let half_bytes: usize =
            half.iter().map(|p| pb::UploadDatasetRequest { payload: Some(p.clone()) }.encoded_len()).sum();
        for payload in std::iter::once(Payload::Header(header)).chain(half.iter().cloned()) {
            send.send(pb::UploadDatasetRequest { payload: Some(payload) }).await.unwrap();
        }
        // Half the stream is through the relay and read by the server: then the network fails.
        while sent_up.load(Ordering::SeqCst) < half_bytes {
            tokio::time::sleep(std::time::Duration::from_millis(5)).await;
        }
        tokio::time::sleep(std::time::Duration::from_millis(200)).await;
        cut.send(()).unwrap();
        // tonic's stub sees its own transport's error (`ope-client` maps it to `UNAVAILABLE`, see
        // `a_call_whose_connection_breaks_is_unavailable_to_the_client`); the stream was never ended.
        let seen = call.await.unwrap().expect_err("the upload cannot succeed");
        assert_eq!(seen.code(), Code::Unknown, "{seen:?}");
        drop(send);

        let cancelled = [
            ("grpc_service", "ope.v1.DatasetService"),
            ("grpc_method", "UploadDataset"),
            ("grpc_type", "client_stream"),
            ("grpc_code", "CANCELLED"),
        ];
        let count = (cuts + 1) as f64;
        let address = service.metrics_address().unwrap();
        crate::metrics::scrape::until(address, |s| s.get("ope_grpc_server_handled_total", &cancelled) == Some(count))
            .await;
        let text = String::from_utf8(logs.0.lock().unwrap().clone()).unwrap();
        let lines: Vec<&str> = text.lines().filter(|l| l.contains("call cancelled")).collect();
        assert_eq!(lines.len(), cuts + 1, "{text}");
        let line = lines[cuts];
        assert!(
            line.contains("grpc_code=\"CANCELLED\"") && line.contains("the client stream failed at message"),
            "{line}"
        );
        assert_eq!(common::stored_rows(&service).await, before, "nothing of a cut upload is stored");
        common::reads_work(service.client()).await;
    }
}

/// A call whose connection breaks reaches the caller of `ope-client` as `UNAVAILABLE` (a transport
/// failure, worth retrying), not as tonic's `UNKNOWN` "transport error".
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_call_whose_connection_breaks_is_unavailable_to_the_client() {
    let service = common::start_with_worker().await;
    let bytes = common::mcap_bytes(&common::demo_dataset(20, 1));
    let good = service.client().upload_mcap("good", "", &bytes).await.expect("valid upload");
    // Far too long to end while it is watched.
    let job = service.client().create_training_job(common::gaussian_job(good.id, 1_000_000, 0)).await.expect("job");
    let (address, _, cut) = relay(service.address()).await;
    let client = ope_client::Client::connect(&format!("http://{address}")).await.unwrap();
    let mut cut = Some(cut);
    let seen = client
        .watch_job(job.id, |_| {
            // The network fails once the first state has arrived.
            if let Some(cut) = cut.take() {
                cut.send(()).unwrap();
            }
        })
        .await
        .expect_err("the watch cannot end");
    let status = common::Failure::status(&seen);
    assert_eq!(status.code(), Code::Unavailable, "{seen}");
    assert!(status.message().starts_with("h2 protocol error: error reading a body from connection"), "{seen}");
    assert!(seen.to_string().starts_with("WatchJob: "), "{seen}");
    service.client().training().cancel_job(pb::CancelJobRequest { id: job.id }).await.expect("cancel");
    service.shutdown().await.expect("shutdown");
}

type Call = std::pin::Pin<Box<dyn std::future::Future<Output = Result<(), tonic::Status>> + Send>>;

/// One known class of bad input: the call, the code it must get, and words its message must hold.
struct Bad {
    class: &'static str,
    code: Code,
    needles: Vec<&'static str>,
    call: Call,
}

fn status_of(e: impl common::Failure) -> tonic::Status {
    e.status().clone()
}

/// Every class of bad input the service refuses, sent to a service holding a dataset, a job, its
/// model and an evaluation: each gets its code and a message naming what was wrong, and after
/// each, every table is bit-identical to before and every `Get*`/`List*` answers.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_known_bad_input_is_refused_and_changes_nothing() {
    use pb::upload_dataset_request::Payload;
    let service = common::start_with_worker().await;
    let client = service.client().clone();
    let bytes = common::mcap_bytes(&common::demo_dataset(20, 1));
    let good = client.upload_mcap("good", "", &bytes).await.expect("valid upload");
    let mut job = common::gaussian_job(good.id, 50, 0);
    job.request_id = "train-1".into();
    let queued = client.create_training_job(job.clone()).await.expect("job");
    let model_id = common::watch(&client, queued.id).await.pop().unwrap().model_id.expect("model");
    let policy = ope_envs::LinearGaussian::demo_policies().targets[0].1.to_mlp().unwrap();
    let ok = common::request(model_id, "p", &policy, 10, 100, 0);
    common::evaluate(&client, ok.clone()).await.expect("an evaluation");
    let before = common::stored_rows(&service).await;

    let mut cases: Vec<Bad> = Vec::new();
    let mut bad = |class, code, needles: &[&'static str], call: Call| {
        cases.push(Bad { class, code, needles: needles.to_vec(), call });
    };
    let upload = |format: pb::DatasetFormat, request_id: &str, body: Vec<Payload>| -> Call {
        let c = client.clone();
        let header = pb::DatasetHeader { format: format as i32, request_id: request_id.into(), ..Default::default() };
        let messages: Vec<_> = std::iter::once(Payload::Header(header))
            .chain(body)
            .map(|p| pb::UploadDatasetRequest { payload: Some(p) })
            .collect();
        Box::pin(async move { c.datasets().upload_dataset(tokio_stream::iter(messages)).await.map(drop) })
    };
    let steps = |steps: Vec<pb::Step>| vec![Payload::Steps(pb::StepBatch { steps })];
    let mcap = |b: &[u8]| vec![Payload::McapChunk(b.to_vec())];
    use pb::DatasetFormat::{Mcap, Steps};

    // Uploads.
    bad(
        "truncated MCAP",
        Code::InvalidArgument,
        &["MCAP", "truncated or corrupt"],
        upload(Mcap, "", mcap(&bytes[..bytes.len() / 2])),
    );
    let mut flipped = bytes.clone();
    flipped[200..260].iter_mut().for_each(|b| *b ^= 0x5a);
    bad("corrupt MCAP", Code::InvalidArgument, &["MCAP"], upload(Mcap, "", mcap(&flipped)));
    bad(
        "MCAP without a Step channel",
        Code::InvalidArgument,
        &["ope.v1.Step"],
        upload(Mcap, "", mcap(&foreign_mcap())),
    );
    let two = |o: Vec<f32>| vec![step("0", 0, vec![0.0, 0.0], 1.0), step("0", 1, o, 1.0)];
    bad(
        "wrong dimensions",
        Code::InvalidArgument,
        &["step 1", "`observation` has 3 values, expected 2"],
        upload(Steps, "", steps(two(vec![0.0; 3]))),
    );
    bad(
        "infinite value",
        Code::InvalidArgument,
        &["step 1", "`observation` holds a non-finite value at position 1"],
        upload(Steps, "", steps(two(vec![0.0, f32::INFINITY]))),
    );
    let mut nan = two(vec![0.0, 0.0]);
    nan[1].reward = f32::NAN;
    bad("NaN value", Code::InvalidArgument, &["step 1", "`reward`"], upload(Steps, "", steps(nan)));
    let gap = vec![step("0", 0, vec![0.0], 1.0), step("0", 2, vec![0.0], 1.0)];
    bad("steps out of order", Code::InvalidArgument, &["expected t=1, got t=2"], upload(Steps, "", steps(gap)));
    let mut early = two(vec![0.0, 0.0]);
    early[0].terminal = true;
    bad("terminal before the end", Code::InvalidArgument, &["step 0", "terminal"], upload(Steps, "", steps(early)));
    bad("no steps", Code::InvalidArgument, &["empty"], upload(Steps, "", vec![]));
    let c = client.clone();
    let headless = vec![pb::UploadDatasetRequest { payload: Some(Payload::McapChunk(bytes.clone())) }];
    bad(
        "no header",
        Code::InvalidArgument,
        &["payload", "header"],
        Box::pin(async move { c.datasets().upload_dataset(tokio_stream::iter(headless)).await.map(drop) }),
    );
    let second = vec![Payload::Header(pb::DatasetHeader::default())];
    bad("a second header", Code::InvalidArgument, &["message 1: a second header"], upload(Steps, "", second));
    bad(
        "payload of the other format",
        Code::InvalidArgument,
        &["expected steps for DATASET_FORMAT_STEPS"],
        upload(Steps, "", mcap(&bytes)),
    );
    bad(
        "no format",
        Code::InvalidArgument,
        &["header.format"],
        upload(pb::DatasetFormat::Unspecified, "", mcap(&bytes)),
    );
    bad("bad request_id", Code::InvalidArgument, &["header.request_id"], upload(Mcap, "a b", mcap(&bytes)));

    // Training jobs.
    let train = |r: pb::CreateTrainingJobRequest| -> Call {
        let c = client.clone();
        Box::pin(async move { c.training().create_training_job(r).await.map(drop) })
    };
    let gaussian = |edit: fn(&mut pb::GaussianHyperparameters)| {
        let mut r = common::gaussian_job(good.id, 10, 0);
        if let Some(pb::create_training_job_request::Hyperparameters::Gaussian(h)) = &mut r.hyperparameters {
            edit(h);
        }
        r
    };
    bad("unknown dataset", Code::NotFound, &["dataset 999 not found"], train(common::gaussian_job(999, 10, 0)));
    let mut r = common::gaussian_job(good.id, 10, 0);
    r.validation_fraction = Some(0.9);
    bad("validation fraction out of range", Code::InvalidArgument, &["validation_fraction"], train(r));
    bad("zero-width layer", Code::InvalidArgument, &["hidden_sizes[0]"], train(gaussian(|h| h.hidden_sizes = vec![0])));
    bad(
        "too wide a layer",
        Code::InvalidArgument,
        &["hidden_sizes[1]"],
        train(gaussian(|h| h.hidden_sizes = vec![8, 5000])),
    );
    let deep = pb::CreateTrainingJobRequest {
        dataset_id: good.id,
        kind: pb::ModelKind::Fqe as i32,
        hyperparameters: Some(pb::create_training_job_request::Hyperparameters::Fqe(pb::FqeHyperparameters {
            policy: Some(ope_client::policy_message("p", &policy)),
            horizon: 10,
            hidden_sizes: vec![8; 10_000],
            ..Default::default()
        })),
        ..Default::default()
    };
    bad(
        "too many hidden layers (FQE)",
        Code::InvalidArgument,
        &["hidden_sizes (layer count)", "10000 is outside [1, 16]"],
        train(deep),
    );
    bad("zero steps", Code::InvalidArgument, &["steps"], train(gaussian(|h| h.steps = Some(0))));
    let mut r = common::gaussian_job(good.id, 10, 0);
    r.ensemble_size = Some(33);
    bad("too large an ensemble", Code::InvalidArgument, &["ensemble_size"], train(r));
    let mut r = common::gaussian_job(good.id, 10, 0);
    r.kind = 0;
    bad("no model kind", Code::InvalidArgument, &["kind"], train(r));
    let mut r = job.clone();
    r.seed = 1;
    bad("request_id reused for another job", Code::AlreadyExists, &["request_id \"train-1\"", "created job"], train(r));

    // Evaluations.
    let evaluate = |edit: &dyn Fn(&mut pb::EvaluatePolicyRequest)| -> Call {
        let c = client.clone();
        let mut r = ok.clone();
        edit(&mut r);
        Box::pin(async move { common::evaluate(&c, r).await.map(drop).map_err(status_of) })
    };
    bad("unknown model", Code::NotFound, &["model 12345 not found"], evaluate(&|r| r.model_id = 12345));
    bad("zero horizon", Code::InvalidArgument, &["horizon"], evaluate(&|r| r.horizon = 0));
    bad(
        "horizon over the limit",
        Code::InvalidArgument,
        &["horizon", "exceeds the limit of 10000"],
        evaluate(&|r| r.horizon = 10_001),
    );
    bad("one rollout", Code::InvalidArgument, &["rollouts"], evaluate(&|r| r.rollouts = 1));
    bad(
        "rollouts over the limit",
        Code::InvalidArgument,
        &["rollouts", "exceeds the limit of 1000000"],
        evaluate(&|r| r.rollouts = 1_000_001),
    );
    bad(
        "rollout batch over the limit",
        Code::InvalidArgument,
        &["batch_size", "exceeds the limit of 65536"],
        evaluate(&|r| r.batch_size = 65_537),
    );
    bad("gamma out of range", Code::InvalidArgument, &["gamma"], evaluate(&|r| r.gamma = 1.5));
    bad(
        "sampler steps for a model without a diffusion sampler",
        Code::InvalidArgument,
        &["sampler_steps", "is a gaussian model, which has no diffusion sampler"],
        evaluate(&|r| r.sampler_steps = Some(8)),
    );
    bad(
        "sampler steps out of range",
        Code::InvalidArgument,
        &["sampler_steps: 1001 is outside [1, 1000]"],
        evaluate(&|r| r.sampler_steps = Some(1001)),
    );
    bad(
        "sampler steps for importance sampling",
        Code::InvalidArgument,
        &["sampler_steps", "only estimators that sample from a transition model"],
        evaluate(&|r| {
            r.estimator = pb::Estimator::Pdwis as i32;
            r.sampler_steps = Some(8);
        }),
    );
    bad(
        "model error for importance sampling",
        Code::InvalidArgument,
        &["include_model_error", "only the model-based estimator"],
        evaluate(&|r| {
            r.estimator = pb::Estimator::Pdwis as i32;
            r.include_model_error = Some(true);
        }),
    );
    bad(
        "model error with shards",
        Code::InvalidArgument,
        &["include_model_error", "not available with shards"],
        evaluate(&|r| {
            r.include_model_error = Some(true);
            r.shards = Some(2);
        }),
    );
    bad(
        "model error at a horizon no validation episode spans",
        Code::FailedPrecondition,
        &["validation episodes hold a window of 500 steps", "shorter horizon"],
        evaluate(&|r| {
            r.include_model_error = Some(true);
            r.horizon = 500;
        }),
    );
    bad(
        "confidence level out of range",
        Code::InvalidArgument,
        &["confidence_level"],
        evaluate(&|r| r.confidence_level = 1.0),
    );
    bad(
        "return quantile level out of range",
        Code::InvalidArgument,
        &["return_quantile_levels"],
        evaluate(&|r| r.return_quantile_levels = vec![1.5]),
    );
    bad(
        "start states of the wrong width",
        Code::InvalidArgument,
        &["start_states"],
        evaluate(&|r| r.start_states = Some(pb::StartStates { observations: vec![0.0; 3] })),
    );
    bad(
        "non-finite start state",
        Code::InvalidArgument,
        &["start_states.observations", "not finite"],
        evaluate(&|r| r.start_states = Some(pb::StartStates { observations: vec![0.0, f32::NAN] })),
    );
    bad("no policy", Code::InvalidArgument, &["policy"], evaluate(&|r| r.policy = None));
    bad(
        "policy with a NaN weight",
        Code::InvalidArgument,
        &["policy.mlp: invalid policy: layers[0].weights[0, 1] is NaN: policy parameters must be finite"],
        evaluate(&|r| {
            if let Some(pb::policy::Kind::Mlp(mlp)) = &mut r.policy.as_mut().unwrap().kind {
                mlp.layers[0].weights[1] = f64::NAN;
            }
        }),
    );
    let wide = ope_core::MlpPolicy::linear(
        vec![0.0; 3],
        vec![1.0; 3],
        vec![vec![0.1; 3]],
        vec![0.0],
        vec![0.1],
        vec![-1.0],
        vec![1.0],
    )
    .unwrap();
    let wide = ope_client::policy_message("wide", &wide);
    bad(
        "policy of other dimensions than the model",
        Code::InvalidArgument,
        &["3 observation"],
        evaluate(&move |r| r.policy = Some(wide.clone())),
    );
    bad(
        "unknown estimator",
        Code::InvalidArgument,
        &["estimator", "unknown value 99"],
        evaluate(&|r| r.estimator = 99),
    );
    bad(
        "dataset_id on a model-based evaluation",
        Code::InvalidArgument,
        &["dataset_id"],
        evaluate(&|r| r.dataset_id = Some(1)),
    );
    bad("bad request_id", Code::InvalidArgument, &["request_id"], evaluate(&|r| r.request_id = "x".repeat(200)));
    let c = client.clone();
    let single = pb::EvaluatePolicySetRequest {
        model_id,
        policies: vec![ok.policy.clone().unwrap()],
        horizon: 10,
        rollouts: 100,
        ..Default::default()
    };
    bad(
        "a policy set of one",
        Code::InvalidArgument,
        &["policies", "got 1"],
        Box::pin(async move { c.evaluation().evaluate_policy_set(single).await.map(drop) }),
    );

    // Lookups, paging, deletes and cancels.
    let c = client.clone();
    bad(
        "unknown dataset id",
        Code::NotFound,
        &["dataset 999"],
        Box::pin(async move { c.datasets().get_dataset(pb::GetDatasetRequest { id: 999 }).await.map(drop) }),
    );
    let c = client.clone();
    bad(
        "unknown job id",
        Code::NotFound,
        &["job 999"],
        Box::pin(async move { c.training().get_job(pb::GetJobRequest { id: 999 }).await.map(drop) }),
    );
    let c = client.clone();
    bad(
        "unknown model id",
        Code::NotFound,
        &["model 999"],
        Box::pin(async move { c.training().get_model(pb::GetModelRequest { id: 999 }).await.map(drop) }),
    );
    let c = client.clone();
    bad(
        "unknown evaluation id",
        Code::NotFound,
        &["evaluation 999"],
        Box::pin(async move { c.evaluation().get_evaluation(pb::GetEvaluationRequest { id: 999 }).await.map(drop) }),
    );
    let c = client.clone();
    bad(
        "bad page token",
        Code::InvalidArgument,
        &["page_token"],
        Box::pin(async move {
            c.datasets()
                .list_datasets(pb::ListDatasetsRequest { page_size: 10, page_token: "garbage".into() })
                .await
                .map(drop)
        }),
    );
    let c = client.clone();
    bad(
        "bad page token",
        Code::InvalidArgument,
        &["page_token"],
        Box::pin(async move {
            c.training()
                .list_jobs(pb::ListJobsRequest { page_token: "-1x".into(), ..Default::default() })
                .await
                .map(drop)
        }),
    );
    let c = client.clone();
    bad(
        "bad page token",
        Code::InvalidArgument,
        &["page_token"],
        Box::pin(async move {
            c.evaluation()
                .list_evaluations(pb::ListEvaluationsRequest { page_token: "?".into(), ..Default::default() })
                .await
                .map(drop)
        }),
    );
    let c = client.clone();
    bad(
        "deleting a dataset in use without force",
        Code::FailedPrecondition,
        &[],
        Box::pin(async move {
            c.datasets().delete_dataset(pb::DeleteDatasetRequest { id: good.id, force: false }).await.map(drop)
        }),
    );
    let c = client.clone();
    bad(
        "deleting an unknown dataset",
        Code::NotFound,
        &["dataset 999"],
        Box::pin(async move {
            c.datasets().delete_dataset(pb::DeleteDatasetRequest { id: 999, force: true }).await.map(drop)
        }),
    );
    let c = client.clone();
    let finished = queued.id;
    bad(
        "cancelling a finished job",
        Code::FailedPrecondition,
        &[],
        Box::pin(async move { c.training().cancel_job(pb::CancelJobRequest { id: finished }).await.map(drop) }),
    );

    let total = cases.len();
    for Bad { class, code, needles, call } in cases {
        let status = call.await.expect_err(class);
        assert_eq!(status.code(), code, "{class}: {}", status.message());
        for needle in needles {
            assert!(status.message().contains(needle), "{class}: {:?} should mention {needle:?}", status.message());
        }
        assert_eq!(common::stored_rows(&service).await, before, "{class} changed what is stored");
        common::reads_work(&client).await;
    }
    assert_eq!(total, 57, "the classes RELIABILITY.md lists");
    service.shutdown().await.expect("shutdown");
}

/// A Step stream that ends cleanly before the count its header announced is refused, not stored
/// as a shorter dataset; one that holds exactly that count is stored.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_step_upload_shorter_than_its_announced_count_stores_nothing() {
    use pb::upload_dataset_request::Payload;
    let service = common::start(Limits::default(), None).await;
    let steps: Vec<pb::Step> = (0..4).map(|t| step("0", t, vec![0.0, t as f32], 1.0)).collect();
    let upload = |expected_steps: Option<u64>, steps: Vec<pb::Step>| {
        let header = pb::DatasetHeader {
            name: "counted".into(),
            format: pb::DatasetFormat::Steps as i32,
            expected_steps,
            ..Default::default()
        };
        [Payload::Header(header), Payload::Steps(pb::StepBatch { steps })]
            .map(|p| pb::UploadDatasetRequest { payload: Some(p) })
    };
    let client = service.client();
    assert_status(
        client.datasets().upload_dataset(tokio_stream::iter(upload(Some(4), steps[..2].to_vec()))).await,
        Code::InvalidArgument,
        &["header.expected_steps", "holds 2 steps", "announced 4"],
    );
    let listed = client.datasets().list_datasets(pb::ListDatasetsRequest::default()).await.expect("list");
    assert!(listed.into_inner().datasets.is_empty(), "the cut upload stored a dataset");
    let stored = client.datasets().upload_dataset(tokio_stream::iter(upload(Some(4), steps))).await.expect("upload");
    assert_eq!(stored.into_inner().statistics.expect("statistics").steps, 4);
}

/// An NPZ upload that is not a zip archive, or an MCAP file sent as NPZ, is refused naming what is
/// wrong, and stores nothing.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bad_npz_upload_is_refused_naming_the_fault() {
    use pb::upload_dataset_request::Payload;
    let service = common::start(Limits::default(), None).await;
    let upload = |bytes: Vec<u8>| {
        let header =
            pb::DatasetHeader { name: "npz".into(), format: pb::DatasetFormat::Npz as i32, ..Default::default() };
        [Payload::Header(header), Payload::NpzChunk(bytes)].map(|p| pb::UploadDatasetRequest { payload: Some(p) })
    };
    let client = service.client();
    assert_status(
        client.datasets().upload_dataset(tokio_stream::iter(upload(b"not a zip".to_vec()))).await,
        Code::InvalidArgument,
        &["NPZ file is not a readable zip archive"],
    );
    let mcap = common::mcap_bytes(&common::demo_dataset(5, 1));
    assert_status(
        client.datasets().upload_dataset(tokio_stream::iter(upload(mcap))).await,
        Code::InvalidArgument,
        &["NPZ"],
    );
    let listed = client.datasets().list_datasets(pb::ListDatasetsRequest::default()).await.expect("list");
    assert!(listed.into_inner().datasets.is_empty(), "a refused upload stored a dataset");
}
