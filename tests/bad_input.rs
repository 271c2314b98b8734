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
