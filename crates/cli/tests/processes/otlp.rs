//! Trace export: `bridge-ope serve --otlp-endpoint` sends a span per gRPC call, named and
//! attributed by OpenTelemetry's RPC conventions, to an OTLP/gRPC collector (here one the test
//! runs, built from the OTLP protocol's own generated service), and what is still batched when
//! the server is stopped reaches it too.

use std::sync::{Arc, Mutex};

use opentelemetry_proto::tonic::collector::trace::v1::{
    trace_service_server::{TraceService, TraceServiceServer},
    ExportTraceServiceRequest, ExportTraceServiceResponse,
};
use opentelemetry_proto::tonic::common::v1::{any_value::Value, KeyValue};

use crate::process::Process;

/// Every span received: its name, its attributes and its resource's attributes, as text.
#[derive(Debug, Clone)]
struct Received {
    name: String,
    attributes: Vec<(String, String)>,
    resource: Vec<(String, String)>,
}

#[derive(Default, Clone)]
struct Collector(Arc<Mutex<Vec<Received>>>);

fn text(attributes: &[KeyValue]) -> Vec<(String, String)> {
    let value = |kv: &KeyValue| match kv.value.as_ref().and_then(|v| v.value.as_ref()) {
        Some(Value::StringValue(s)) => s.clone(),
        Some(Value::IntValue(i)) => i.to_string(),
        other => format!("{other:?}"),
    };
    attributes.iter().map(|kv| (kv.key.clone(), value(kv))).collect()
}

#[tonic::async_trait]
impl TraceService for Collector {
    async fn export(
        &self,
        request: tonic::Request<ExportTraceServiceRequest>,
    ) -> Result<tonic::Response<ExportTraceServiceResponse>, tonic::Status> {
        let mut received = self.0.lock().unwrap();
        for resource_spans in request.into_inner().resource_spans {
            let resource = text(&resource_spans.resource.map(|r| r.attributes).unwrap_or_default());
            for span in resource_spans.scope_spans.into_iter().flat_map(|s| s.spans) {
                received.push(Received {
                    name: span.name,
                    attributes: text(&span.attributes),
                    resource: resource.clone(),
                });
            }
        }
        Ok(tonic::Response::new(ExportTraceServiceResponse::default()))
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn each_grpc_call_is_exported_as_a_span_with_its_status() {
    let collector = Collector::default();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let endpoint = format!("http://{}", listener.local_addr().unwrap());
    let incoming = tokio_stream::wrappers::TcpListenerStream::new(listener);
    let server = tonic::transport::Server::builder().add_service(TraceServiceServer::new(collector.clone()));
    tokio::spawn(server.serve_with_incoming(incoming));

    let dir = tempfile::tempdir().unwrap();
    let database = dir.path().join("db.sqlite");
    let args =
        ["serve", "--listen", "127.0.0.1:0", "--database", database.to_str().unwrap(), "--otlp-endpoint", &endpoint];
    let mut serve = Process::spawn(&args, dir.path().join("serve.log"));
    let address = serve.served_address().await;
    let client = ope_client::Client::connect(&format!("http://{address}")).await.unwrap();
    client.list_datasets().await.unwrap();
    let missing = client.get_dataset(99).await.unwrap_err();
    assert_eq!(missing.status().unwrap().code(), tonic::Code::NotFound);
    drop(client);
    let status = tokio::task::spawn_blocking(move || (serve.terminate(), serve)).await.unwrap();
    assert!(status.0.success(), "the server exited with {}: {:?}", status.0, status.1.logged());

    let received = collector.0.lock().unwrap().clone();
    let span = |name: &str| {
        received.iter().find(|s| s.name == name).unwrap_or_else(|| panic!("no span {name} in {received:#?}")).clone()
    };
    let attribute = |s: &Received, key: &str| s.attributes.iter().find(|(k, _)| k == key).map(|(_, v)| v.clone());
    let listed = span("ope.v1.DatasetService/ListDatasets");
    assert_eq!(attribute(&listed, "rpc.system").as_deref(), Some("grpc"));
    assert_eq!(attribute(&listed, "rpc.service").as_deref(), Some("ope.v1.DatasetService"));
    assert_eq!(attribute(&listed, "rpc.method").as_deref(), Some("ListDatasets"));
    assert_eq!(attribute(&listed, "rpc.grpc.status_code").as_deref(), Some("0"));
    let got = span("ope.v1.DatasetService/GetDataset");
    assert_eq!(attribute(&got, "rpc.grpc.status_code").as_deref(), Some("5"), "NOT_FOUND: {got:?}");
    assert!(listed.resource.contains(&("service.name".to_string(), "bridge-ope".to_string())), "{:?}", listed.resource);
}
