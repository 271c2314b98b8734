//! Malformed requests get the right status and a message that says what was wrong and where,
//! and nothing already stored is lost or changed.

use ope_integration_tests as common;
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

fn assert_status<T: std::fmt::Debug>(result: Result<T, impl common::Failure>, code: Code, needles: &[&str]) {
    let failure = result.expect_err("the request must fail");
    let status = failure.status();
    assert_eq!(status.code(), code, "unexpected code for: {}", status.message());
    for needle in needles {
        assert!(status.message().contains(needle), "message {:?} should mention {needle:?}", status.message());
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
        // The client sees its own transport's error; the stream was never ended.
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
