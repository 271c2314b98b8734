//! Transport security through the real service over loopback: TLS with a CA made at test time,
//! mutual TLS with `client_ca`, and bearer tokens on top of TLS. Health and reflection are served
//! over TLS too.

use std::time::Duration;

use futures::StreamExt;
use ope_client::{tls::ClientTlsFiles, Client, ClientError, ConnectOptions};
use ope_integration_tests::tls::TestPki;
use ope_service::{auth, Authentication, RunningService, Security, ServiceConfig, Tokens};
use tonic::{transport::ClientTlsConfig, Code};
use tonic_health::pb::{health_check_response::ServingStatus, health_client::HealthClient, HealthCheckRequest};

/// A service with TLS from `pki` (requiring client certificates from `client_ca`, if given),
/// without a worker; its own client uses `client`.
async fn start(pki: &TestPki, client_ca: Option<&TestPki>, client: ConnectOptions) -> RunningService {
    let config = ServiceConfig {
        worker: None,
        security: Security { tls: Some(pki.server_tls(client_ca)), ..Default::default() },
        client,
        ..Default::default()
    };
    ope_service::start(config).await.expect("start the service")
}

fn over_tls(tls: ClientTlsConfig) -> ConnectOptions {
    ConnectOptions { tls: Some(tls), ..Default::default() }
}

/// Connects to `service` and lists its datasets; the error, with every cause, if either fails.
/// (A TLS 1.3 server checks the client's certificate after the client has finished its half of
/// the handshake, so that refusal comes with the first call, as a closed connection.)
async fn connect_and_call(service: &RunningService, scheme: &str, options: &ConnectOptions) -> Result<(), String> {
    let url = format!("{scheme}://{}", service.address());
    let client = Client::connect_with(&url, options).await.map_err(|e| e.to_string())?;
    client.list_datasets().await.map(drop).map_err(|e| match e.status() {
        Some(status) => format!("{:?} {}: {}", status.code(), status.message(), causes(status)),
        None => e.to_string(),
    })
}

fn causes(error: &dyn std::error::Error) -> String {
    let mut text = Vec::new();
    let mut source = error.source();
    while let Some(cause) = source {
        text.push(cause.to_string());
        source = cause.source();
    }
    text.join(": ")
}

async fn wait_until_serving(channel: tonic::transport::Channel) {
    let mut health = HealthClient::new(channel);
    for _ in 0..200 {
        let status = health.check(HealthCheckRequest { service: String::new() }).await.expect("health over TLS");
        if status.into_inner().status() == ServingStatus::Serving {
            return;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    panic!("the service never reported SERVING");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_trusting_the_servers_ca_calls_the_api_health_and_reflection_over_tls() {
    use tonic_reflection::pb::v1::{
        server_reflection_client::ServerReflectionClient, server_reflection_request::MessageRequest,
        server_reflection_response::MessageResponse, ServerReflectionRequest,
    };
    let pki = TestPki::new("test CA");
    let service = start(&pki, None, over_tls(pki.client_tls(None))).await;
    assert!(service.client().list_datasets().await.expect("an RPC over TLS").is_empty());
    wait_until_serving(service.client().channel().clone()).await;

    let list = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut reflection = ServerReflectionClient::new(service.client().channel().clone());
    let mut answers = reflection.server_reflection_info(tokio_stream::iter([list])).await.unwrap().into_inner();
    let answer = answers.next().await.expect("an answer").expect("reflection over TLS");
    let Some(MessageResponse::ListServicesResponse(services)) = answer.message_response else {
        panic!("not a service list: {answer:?}")
    };
    assert!(services.service.iter().any(|s| s.name == "ope.v1.DatasetService"), "{services:?}");

    // The server's certificate also names localhost.
    let by_name = Client::connect_with(
        &format!("https://localhost:{}", service.address().port()),
        &over_tls(pki.client_tls(None)),
    )
    .await
    .expect("connect by name");
    by_name.list_datasets().await.expect("an RPC by name");
    service.shutdown().await.expect("shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_trusting_another_ca_is_refused_with_a_certificate_error() {
    let pki = TestPki::new("test CA");
    let service = start(&pki, None, over_tls(pki.client_tls(None))).await;
    let other = TestPki::new("other CA");
    let refused = connect_and_call(&service, "https", &over_tls(other.client_tls(None)))
        .await
        .expect_err("a server certificate from a CA the client does not trust");
    assert!(refused.contains("invalid peer certificate") && refused.contains("UnknownIssuer"), "{refused}");

    // A name the server's certificate does not carry is refused too.
    let files = ClientTlsFiles { ca: Some(pki.ca()), domain: Some("elsewhere.example".into()), ..Default::default() };
    let wrong_name = over_tls(ope_client::tls::client_config(&files).unwrap());
    let refused = connect_and_call(&service, "https", &wrong_name).await.expect_err("a certificate for another name");
    assert!(refused.contains("invalid peer certificate: certificate not valid for name"), "{refused}");
    service.shutdown().await.expect("shutdown");
}

/// A renewed certificate is presented to new connections within the reload interval, with no
/// restart; a connection opened before the renewal goes on working.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_renewed_server_certificate_is_served_without_a_restart() {
    let pki = TestPki::new("test CA");
    let service = start(&pki, None, over_tls(pki.client_tls(None))).await;
    connect_and_call(&service, "https", &over_tls(pki.client_tls(None))).await.expect("the first certificate");
    let open = Client::connect_with(&format!("https://{}", service.address()), &over_tls(pki.client_tls(None)))
        .await
        .expect("a connection opened before the renewal");
    open.list_datasets().await.expect("a call before the renewal");

    let renewed = TestPki::new("renewed CA");
    pki.renew_server_identity_from(&renewed);
    tokio::time::sleep(ope_service::tls::RELOAD_CHECK_INTERVAL + Duration::from_millis(200)).await;
    // The first handshake after the interval looks at the files and presents the new pair.
    let served = connect_and_call(&service, "https", &over_tls(renewed.client_tls(None))).await;
    served.expect("the renewed certificate is served");
    let stale = connect_and_call(&service, "https", &over_tls(pki.client_tls(None))).await;
    let stale = stale.expect_err("a client trusting only the old CA");
    assert!(stale.contains("UnknownIssuer"), "{stale}");
    open.list_datasets().await.expect("the connection opened before the renewal still works");
    service.shutdown().await.expect("shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_plain_text_client_gets_nothing_from_a_tls_server_and_tls_settings_need_https() {
    let pki = TestPki::new("test CA");
    let service = start(&pki, None, over_tls(pki.client_tls(None))).await;
    let plain = connect_and_call(&service, "http", &ConnectOptions::default()).await;
    plain.expect_err("plain text against TLS");

    // TLS settings with an http:// URL would be ignored by the transport: refused instead.
    let refused = Client::connect_with(&format!("http://{}", service.address()), &over_tls(pki.client_tls(None)))
        .await
        .expect_err("TLS settings for http://");
    assert!(matches!(refused, ClientError::TlsNeedsHttps { .. }), "{refused}");
    service.shutdown().await.expect("shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_a_client_ca_only_clients_with_a_certificate_it_issued_are_served() {
    let pki = TestPki::new("test CA");
    let clients = TestPki::new("client CA");
    let good = over_tls(pki.client_tls(Some(clients.client_identity())));
    let service = start(&pki, Some(&clients), good.clone()).await;

    assert!(service.client().list_datasets().await.expect("a client with a good certificate").is_empty());
    wait_until_serving(service.client().channel().clone()).await;
    connect_and_call(&service, "https", &good).await.expect("a second good client");

    connect_and_call(&service, "https", &over_tls(pki.client_tls(None)))
        .await
        .expect_err("a client without a certificate");
    // Issued by the server's own CA, but not by the client CA.
    let stranger = over_tls(pki.client_tls(Some(pki.client_identity())));
    connect_and_call(&service, "https", &stranger).await.expect_err("a certificate from another CA");
    service.shutdown().await.expect("shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bearer_tokens_still_apply_over_tls() {
    let pki = TestPki::new("test CA");
    let line = format!("walt write {}\n", auth::token_digest("writer-token"));
    let tokens = Tokens::parse(&line, "test tokens").unwrap();
    let config = ServiceConfig {
        worker: None,
        security: Security {
            authentication: Some(Authentication { tokens, protect_reflection: false }),
            tls: Some(pki.server_tls(None)),
        },
        client: ConnectOptions { token: Some("writer-token".into()), tls: Some(pki.client_tls(None)) },
        ..Default::default()
    };
    let service = ope_service::start(config).await.expect("start the service");
    service.client().list_datasets().await.expect("a known token over TLS");

    let without_token = connect_and_call(&service, "https", &over_tls(pki.client_tls(None))).await;
    let refused = without_token.expect_err("no token");
    assert!(refused.starts_with(&format!("{:?}", Code::Unauthenticated)), "{refused}");
    wait_until_serving(service.client().channel().clone()).await;
    service.shutdown().await.expect("shutdown");
}
