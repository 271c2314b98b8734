//! Authentication through the real service: bearer tokens with roles on every method of the API,
//! who may delete and cancel whose work, what the service records as `created_by`, and that
//! health stays open and reflection is open or protected as configured.

use std::time::Duration;

use futures::StreamExt;
use ope_client::{Client, ConnectOptions};
use ope_envs::LinearPolicy;
use ope_integration_tests as common;
use ope_proto::v1 as pb;
use ope_service::{auth, Authentication, Role, RunningService, Security, ServiceConfig, Tokens};
use tonic::{Code, Status};
use tonic_health::pb::{health_check_response::ServingStatus, health_client::HealthClient, HealthCheckRequest};

const READER: &str = "reader-token";
const WRITER: &str = "writer-token";
const OTHER_WRITER: &str = "other-writer-token";
const ADMIN: &str = "admin-token";

fn tokens() -> Tokens {
    let line = |name: &str, role: &str, token: &str| format!("{name} {role} {}\n", auth::token_digest(token));
    let text = [
        line("rita", "read", READER),
        line("walt", "write", WRITER),
        line("wendy", "write", OTHER_WRITER),
        line("ada", "admin", ADMIN),
    ]
    .concat();
    Tokens::parse(&text, "test tokens").unwrap()
}

/// A service that checks `tokens()`, without a worker (jobs stay queued unless a test trains);
/// its own client calls as walt (write).
async fn start(protect_reflection: bool) -> RunningService {
    let config = ServiceConfig {
        worker: None,
        security: Security {
            authentication: Some(Authentication { tokens: tokens(), protect_reflection }),
            ..Default::default()
        },
        client: ConnectOptions { token: Some(WRITER.into()), ..Default::default() },
        ..Default::default()
    };
    ope_service::start(config).await.expect("start the service")
}

async fn client(service: &RunningService, token: Option<&str>) -> Client {
    let options = ConnectOptions { token: token.map(String::from), ..Default::default() };
    Client::connect_with(&format!("http://{}", service.address()), &options).await.expect("connect")
}

fn target() -> pb::Policy {
    let policy = LinearPolicy { gain: vec![vec![-0.3, -0.5]], offset: vec![0.0], noise_std: vec![0.35] };
    ope_client::policy_message("target", &policy.to_mlp().unwrap())
}

/// Things the calls work on, all created by walt: a dataset with logged propensities (so that
/// importance sampling evaluates it without a model), a trained model and an evaluation.
struct Fixtures {
    owner: Client,
    dataset: i64,
    model: i64,
    evaluation: i64,
}

impl Fixtures {
    async fn new(service: &RunningService) -> Fixtures {
        let owner = service.client().clone();
        let dataset = owner.upload_mcap("lg", "", &common::mcap_bytes(&common::demo_dataset(40, 3))).await.unwrap();
        // A worker only for the fixture's model, so that later jobs stay queued.
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let database = service.database().to_owned();
        let worker = tokio::spawn(async move {
            let shutdown = async move {
                let _ = stopped.await;
            };
            ope_service::serve_worker(&database, Default::default(), common::fast_worker("fixtures"), None, shutdown)
                .await
        });
        let trained = owner.train(common::gaussian_job(dataset.id, 50, 0), |_| {}).await.expect("train");
        stop.send(()).unwrap();
        worker.await.unwrap().unwrap();
        let evaluation = owner.evaluate(Self::importance(dataset.id), |_| {}).await.expect("evaluate").evaluation_id;
        Fixtures { owner, dataset: dataset.id, model: trained.model.id, evaluation }
    }

    fn importance(dataset: i64) -> pb::EvaluatePolicyRequest {
        pb::EvaluatePolicyRequest {
            dataset_id: Some(dataset),
            policy: Some(target()),
            horizon: 5,
            estimator: pb::Estimator::Pdwis as i32,
            ..Default::default()
        }
    }

    /// A new small dataset of walt's, for a call that deletes one.
    async fn fresh_dataset(&self) -> i64 {
        self.owner.upload_mcap("spare", "", &common::mcap_bytes(&common::demo_dataset(3, 9))).await.unwrap().id
    }

    /// A new queued job of walt's, for a call that cancels one.
    async fn fresh_job(&self) -> i64 {
        let job = common::gaussian_job(self.dataset, 10, 1);
        self.owner.create_training_job(job).await.unwrap().id
    }
}

/// Makes one call of `method` as `client`; `Ok` when the service admitted it and answered.
async fn call(client: &Client, method: &str, f: &Fixtures) -> Result<(), Status> {
    let name = method.rsplit('/').next().unwrap();
    match name {
        "UploadDataset" => client
            .upload_mcap("up", "", &common::mcap_bytes(&common::demo_dataset(3, 5)))
            .await
            .map(drop)
            .map_err(|e| e.status().cloned().unwrap_or_else(|| panic!("{e}"))),
        "GetDataset" => client.datasets().get_dataset(pb::GetDatasetRequest { id: f.dataset }).await.map(drop),
        "ListDatasets" => client.datasets().list_datasets(pb::ListDatasetsRequest::default()).await.map(drop),
        "DeleteDataset" => {
            let id = f.fresh_dataset().await;
            client.datasets().delete_dataset(pb::DeleteDatasetRequest { id, force: true }).await.map(drop)
        }
        "CreateTrainingJob" => {
            client.training().create_training_job(common::gaussian_job(f.dataset, 10, 2)).await.map(drop)
        }
        "GetJob" => client.training().get_job(pb::GetJobRequest { id: 1 }).await.map(drop),
        "ListJobs" => client.training().list_jobs(pb::ListJobsRequest::default()).await.map(drop),
        "WatchJob" => {
            let mut events = client.training().watch_job(pb::WatchJobRequest { id: 1 }).await?.into_inner();
            events.next().await.expect("an event").map(drop)
        }
        "CancelJob" => {
            let id = f.fresh_job().await;
            client.training().cancel_job(pb::CancelJobRequest { id }).await.map(drop)
        }
        "GetModel" => client.training().get_model(pb::GetModelRequest { id: f.model }).await.map(drop),
        "ListModels" => client.training().list_models(pb::ListModelsRequest::default()).await.map(drop),
        "EvaluatePolicy" => {
            let mut stream = client.evaluation().evaluate_policy(Fixtures::importance(f.dataset)).await?.into_inner();
            stream.next().await.expect("an estimate").map(drop)
        }
        "EvaluateRemotePolicy" => {
            let request =
                pb::EvaluatePolicyRequest { model_id: f.model, horizon: 2, rollouts: 2, ..Default::default() };
            let first = pb::RemotePolicyMessage { message: Some(pb::remote_policy_message::Message::Request(request)) };
            let (tx, rx) = tokio::sync::mpsc::channel(4);
            tx.send(first).await.unwrap();
            let mut events =
                client.evaluation().evaluate_remote_policy(tokio_stream::wrappers::ReceiverStream::new(rx)).await?;
            // The first event (its first progress or a request for actions) names the stored
            // evaluation: the call was admitted and runs; dropping it ends it.
            let event = events.get_mut().next().await.expect("an event")?;
            assert!(event.evaluation_id > 0, "{event:?}");
            Ok(())
        }
        "EvaluatePolicySet" => {
            let policy = ope_envs::LinearGaussian::demo_policies().behavior.to_mlp().unwrap();
            let request = pb::EvaluatePolicySetRequest {
                model_id: f.model,
                policies: vec![ope_client::policy_message("a", &policy), ope_client::policy_message("b", &policy)],
                horizon: 2,
                rollouts: 2,
                ..Default::default()
            };
            let mut stream = client.evaluation().evaluate_policy_set(request).await?.into_inner();
            stream.next().await.expect("a message").map(drop)
        }
        "GetEvaluation" => {
            client.evaluation().get_evaluation(pb::GetEvaluationRequest { id: f.evaluation }).await.map(drop)
        }
        "ListEvaluations" => {
            client.evaluation().list_evaluations(pb::ListEvaluationsRequest::default()).await.map(drop)
        }
        "WatchEvaluation" => {
            let request = pb::WatchEvaluationRequest { id: f.evaluation };
            let mut stream = client.evaluation().watch_evaluation(request).await?.into_inner();
            stream.next().await.expect("the stored estimate").map(drop)
        }
        "CancelEvaluation" => {
            // Finished evaluations cannot be cancelled: admitted, the call is FAILED_PRECONDITION.
            match client.evaluation().cancel_evaluation(pb::CancelEvaluationRequest { id: f.evaluation }).await {
                Err(s) if s.code() == Code::FailedPrecondition => Ok(()),
                other => other.map(drop),
            }
        }
        other => panic!("no call for {other}: add one to this table"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn each_role_can_call_exactly_the_methods_it_may() {
    let service = start(false).await;
    let fixtures = Fixtures::new(&service).await;
    let roles = [(Role::Read, READER), (Role::Write, WRITER), (Role::Admin, ADMIN)];
    for (role, token) in roles {
        let caller = client(&service, Some(token)).await;
        for &(method, needed) in auth::METHOD_ROLES {
            let outcome = call(&caller, method, &fixtures).await;
            if role >= needed {
                outcome.unwrap_or_else(|s| panic!("{role} calling {method}: {:?} {}", s.code(), s.message()));
            } else {
                let status = outcome.expect_err(method);
                assert_eq!(status.code(), Code::PermissionDenied, "{role} calling {method}: {}", status.message());
                let needs = format!("{method} needs the {needed} role");
                assert!(status.message().contains(&needs), "{}", status.message());
            }
        }
    }
    service.shutdown().await.expect("shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_missing_or_unknown_token_is_unauthenticated_on_every_method() {
    let service = start(false).await;
    let fixtures = Fixtures::new(&service).await;
    let datasets_before = fixtures.owner.list_datasets().await.unwrap().len();
    for token in [None, Some("not-a-known-token"), Some(auth::token_digest(WRITER).as_str())] {
        let caller = client(&service, token).await;
        for &(method, needed) in auth::METHOD_ROLES {
            let status = call(&caller, method, &fixtures).await.expect_err(method);
            assert_eq!(status.code(), Code::Unauthenticated, "{token:?} calling {method}: {}", status.message());
            assert!(status.message().contains(&format!("needs the {needed} role")), "{}", status.message());
        }
    }
    // The refused deletes deleted nothing: each made one spare dataset, and all are still there.
    let spares = 3;
    assert_eq!(fixtures.owner.list_datasets().await.unwrap().len(), datasets_before + spares);
    service.shutdown().await.expect("shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn writers_change_only_their_own_work_and_admins_anyones() {
    let service = start(false).await;
    let walt = service.client().clone();
    let wendy = client(&service, Some(OTHER_WRITER)).await;
    let ada = client(&service, Some(ADMIN)).await;

    let dataset = walt.upload_mcap("walts", "", &common::mcap_bytes(&common::demo_dataset(20, 4))).await.unwrap();
    assert_eq!(dataset.created_by, "walt");
    let job = walt.create_training_job(common::gaussian_job(dataset.id, 10, 0)).await.unwrap();
    assert_eq!(job.created_by, "walt");
    let evaluated = wendy.evaluate(Fixtures::importance(dataset.id), |_| {}).await.unwrap();
    let stored = walt.evaluation().get_evaluation(pb::GetEvaluationRequest { id: evaluated.evaluation_id }).await;
    assert_eq!(stored.unwrap().into_inner().created_by, "wendy");

    // Wendy may not cancel Walt's job nor delete his dataset, and Walt may not delete his own
    // dataset while Wendy's evaluation of it would go with it.
    let refused = wendy.training().cancel_job(pb::CancelJobRequest { id: job.id }).await.unwrap_err();
    assert_eq!(refused.code(), Code::PermissionDenied, "{}", refused.message());
    assert!(
        refused.message().contains(&format!("job {} was created by principal \"walt\"", job.id)),
        "{}",
        refused.message()
    );
    assert!(refused.message().contains("needs the admin role"), "{}", refused.message());
    let get_job = |id| {
        let walt = walt.clone();
        async move { walt.training().get_job(pb::GetJobRequest { id }).await.unwrap().into_inner() }
    };
    assert_eq!(get_job(job.id).await.state(), pb::JobState::Queued);
    for (who, force) in [(&wendy, false), (&wendy, true), (&walt, true)] {
        let request = pb::DeleteDatasetRequest { id: dataset.id, force };
        let refused = who.datasets().delete_dataset(request).await.unwrap_err();
        assert_eq!(refused.code(), Code::PermissionDenied, "{}", refused.message());
    }
    let still = walt.datasets().get_dataset(pb::GetDatasetRequest { id: dataset.id }).await.unwrap().into_inner();
    assert_eq!(still, dataset, "refused deletes leave the dataset as it was");

    // Walt cancels his own job; Ada, an admin, deletes what is left, Wendy's evaluation included.
    let cancelled = walt.training().cancel_job(pb::CancelJobRequest { id: job.id }).await.unwrap().into_inner();
    assert_eq!((cancelled.state(), cancelled.created_by.as_str()), (pb::JobState::Cancelled, "walt"));
    ada.datasets()
        .delete_dataset(pb::DeleteDatasetRequest { id: dataset.id, force: true })
        .await
        .expect("admin deletes");
    let gone = walt.datasets().get_dataset(pb::GetDatasetRequest { id: dataset.id }).await.unwrap_err();
    assert_eq!(gone.code(), Code::NotFound);
    service.shutdown().await.expect("shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_stays_open_and_reflection_is_open_or_protected() {
    use tonic_reflection::pb::v1::{
        server_reflection_client::ServerReflectionClient, server_reflection_request::MessageRequest,
        ServerReflectionRequest,
    };
    let list = || ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    for protect in [false, true] {
        let service = start(protect).await;
        let anonymous = client(&service, None).await;
        let mut health = HealthClient::new(anonymous.channel().clone());
        let mut serving = false;
        for _ in 0..200 {
            let r = health.check(HealthCheckRequest { service: String::new() }).await.expect("health is open");
            if r.into_inner().status() == ServingStatus::Serving {
                serving = true;
                break;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        assert!(serving);

        let mut reflection = ServerReflectionClient::new(anonymous.channel().clone());
        let answer = async {
            let mut responses = reflection.server_reflection_info(tokio_stream::iter([list()])).await?.into_inner();
            responses.next().await.expect("an answer").map(drop)
        };
        match (protect, answer.await) {
            (false, Ok(())) => {}
            (true, Err(status)) => assert_eq!(status.code(), Code::Unauthenticated, "{}", status.message()),
            (protect, other) => panic!("protect_reflection {protect}: {other:?}"),
        }
        let reader = client(&service, Some(READER)).await;
        let mut reflection = ServerReflectionClient::new(reader.transport());
        let mut responses = reflection.server_reflection_info(tokio_stream::iter([list()])).await.unwrap().into_inner();
        responses.next().await.expect("an answer").expect("a reader may always reflect");
        service.shutdown().await.expect("shutdown");
    }
}
