//! An ONNX policy (`crates/onnx/fixtures/mlp_policy.onnx`, the graph torch.onnx.export writes for
//! a small MLP) through the real service: its model-based estimate equals that of the same
//! network sent as an inline MLP, in a policy set the two are the same policy, and what the
//! service cannot take is refused naming `policy.onnx`.

use ope_core::MlpPolicy;
use ope_integration_tests as common;
use ope_proto::v1 as pb;
use tonic_types::StatusExt;

const MODEL: &[u8] = include_bytes!("../crates/onnx/fixtures/mlp_policy.onnx");
const FIXTURE: &str = include_str!("../crates/onnx/fixtures/mlp_policy.json");
const NOISE: f64 = 0.2;

/// The fixture's network as an inline MLP with the same noise and bounds.
fn same_mlp() -> MlpPolicy {
    let fixture: serde_json::Value = serde_json::from_str(FIXTURE).unwrap();
    let base: MlpPolicy = serde_json::from_value(fixture["mlp"].clone()).unwrap();
    MlpPolicy::new(base.obs_mean, base.obs_std, base.layers, base.output, vec![NOISE], vec![-1.0], vec![1.0]).unwrap()
}

fn onnx(model: &[u8]) -> pb::Policy {
    ope_client::onnx_policy_message("onnx", model.to_vec(), vec![NOISE], vec![-1.0], vec![1.0])
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_onnx_policy_is_evaluated_as_the_same_inline_mlp() {
    let service = common::start_with_worker().await;
    let client = service.client();
    let dataset = client.upload_mcap("lg", "", &common::mcap_bytes(&common::demo_dataset(40, 3))).await.unwrap();
    let job = client.create_training_job(common::gaussian_job(dataset.id, 300, 1)).await.unwrap();
    let model = ope_client::model_of(common::watch(client, job.id).await.last().unwrap()).unwrap();

    let mlp = common::request(model, "mlp", &same_mlp(), 20, 400, 9);
    let (_, inline, _) = common::evaluate(client, mlp.clone()).await.unwrap();
    let as_onnx = pb::EvaluatePolicyRequest { policy: Some(onnx(MODEL)), ..mlp.clone() };
    let (_, from_onnx, _) = common::evaluate(client, as_onnx.clone()).await.unwrap();
    // The same noise draws on means that differ only by f32 rounding.
    let tolerance = 1e-4 * (1.0 + inline.value.abs());
    assert!(
        (from_onnx.value - inline.value).abs() < tolerance,
        "ONNX {} against MLP {}",
        from_onnx.value,
        inline.value
    );
    assert!((from_onnx.standard_error - inline.standard_error).abs() < tolerance);

    // In a policy set with common random numbers the two are one policy: no difference.
    let set = pb::EvaluatePolicySetRequest {
        model_id: model,
        policies: vec![onnx(MODEL), mlp.policy.clone().unwrap()],
        horizon: 20,
        gamma: 1.0,
        rollouts: 200,
        seed: 4,
        ..Default::default()
    };
    let set = client.evaluate_policy_set(set, |_| {}).await.unwrap().set;
    assert_eq!(set.differences.len(), 1);
    assert!(set.differences[0].difference.abs() < 1e-3, "{:?}", set.differences[0]);

    // Refused, naming the field: bytes that are no ONNX model, noise of the wrong length, and
    // estimators that need the policy's density in closed form.
    let refused = |request: pb::EvaluatePolicyRequest| {
        let client = client.clone();
        async move {
            let e = common::evaluate(&client, request).await.unwrap_err();
            let status = e.status().cloned().expect("a status");
            assert_eq!(status.code(), tonic::Code::InvalidArgument, "{status:?}");
            let details = status.get_error_details();
            let field = details.bad_request().unwrap().field_violations[0].field.clone();
            (field, status.message().to_string())
        }
    };
    let (field, message) = refused(pb::EvaluatePolicyRequest { policy: Some(onnx(b"no model")), ..mlp.clone() }).await;
    assert_eq!(field, "policy.onnx");
    assert!(message.starts_with("policy.onnx: the ONNX model could not be loaded"), "{message}");
    let two_noises = ope_client::onnx_policy_message("x", MODEL.to_vec(), vec![0.1, 0.1], vec![], vec![]);
    let (_, message) = refused(pb::EvaluatePolicyRequest { policy: Some(two_noises), ..mlp.clone() }).await;
    assert!(message.contains("noise_std has 2 values, but the ONNX model outputs 1 actions"), "{message}");
    let importance =
        pb::EvaluatePolicyRequest { estimator: pb::Estimator::Pdwis as i32, rollouts: 0, ..as_onnx.clone() };
    let (field, message) = refused(importance).await;
    assert_eq!(field, "policy.onnx");
    assert!(message.contains("need the policy's density in closed form"), "{message}");
    service.shutdown().await.expect("shutdown");
}
