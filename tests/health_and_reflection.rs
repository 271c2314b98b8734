//! The standard health service and server reflection are part of the contract: CI and operators
//! call the service with grpcurl, which knows nothing but what reflection tells it.

use std::{process::Command, time::Duration};

use ope_integration_tests as common;
use tonic_health::pb::{health_check_response::ServingStatus, health_client::HealthClient, HealthCheckRequest};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_reports_serving_for_the_server_and_each_service() {
    let service = common::start_with_worker().await;
    let mut health = HealthClient::new(service.client().channel().clone());
    for name in ["", "ope.v1.DatasetService", "ope.v1.TrainingService", "ope.v1.EvaluationService"] {
        let mut status = ServingStatus::Unknown;
        for _ in 0..100 {
            let r = health
                .check(HealthCheckRequest { service: name.to_string() })
                .await
                .expect("health check")
                .into_inner();
            status = r.status();
            if status == ServingStatus::Serving {
                break;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        assert_eq!(status, ServingStatus::Serving, "service {name:?}");
    }
    let unknown = health.check(HealthCheckRequest { service: "no.such.Service".into() }).await;
    assert_eq!(unknown.expect_err("unknown service").code(), tonic::Code::NotFound);
    service.shutdown().await.expect("shutdown");
}

/// Runs `tests/reflection_client.py` (Python grpcio + grpcio-reflection, installed from
/// `tests/requirements.txt`): it lists the services, resolves `ope.v1.EvaluationService` and
/// calls `ListEvaluations` with a request built only from the reflected descriptors.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_reflection_client_lists_resolves_and_calls() {
    let service = common::start_with_worker().await;
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/reflection_client.py");
    let address = service.address().to_string();
    let output = tokio::task::spawn_blocking(move || Command::new("python3").arg(script).arg(address).output())
        .await
        .expect("join")
        .expect("python3 runs (install the test requirements: pip install -r tests/requirements.txt)");
    let stdout = String::from_utf8_lossy(&output.stdout);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "reflection client failed:\n{stdout}\n{stderr}");
    for needle in [
        "ope.v1.DatasetService",
        "ope.v1.TrainingService",
        "ope.v1.EvaluationService",
        "grpc.health.v1.Health",
        "EvaluatePolicy",
        "ListEvaluations ok",
    ] {
        assert!(stdout.contains(needle), "missing {needle:?} in:\n{stdout}");
    }
    service.shutdown().await.expect("shutdown");
}
