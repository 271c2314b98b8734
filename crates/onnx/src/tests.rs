use ope_core::MlpPolicy;
use rand::SeedableRng;

use super::*;

const MODEL: &[u8] = include_bytes!("../fixtures/mlp_policy.onnx");
const FIXTURE: &str = include_str!("../fixtures/mlp_policy.json");

fn fixture() -> serde_json::Value {
    serde_json::from_str(FIXTURE).unwrap()
}

fn floats(v: &serde_json::Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
}

/// The fixture's observations, row-major, and their reference means.
fn vectors() -> (Vec<f32>, Vec<f64>) {
    let f = fixture();
    let rows = f["observations"].as_array().unwrap();
    let observations = rows.iter().flat_map(floats).map(|x| x as f32).collect();
    let means = f["means"].as_array().unwrap().iter().flat_map(floats).collect();
    (observations, means)
}

/// The same network as an inline MLP policy.
fn as_mlp(noise_std: Vec<f64>, low: Vec<f64>, high: Vec<f64>) -> MlpPolicy {
    let base: MlpPolicy = serde_json::from_value(fixture()["mlp"].clone()).unwrap();
    MlpPolicy::new(base.obs_mean, base.obs_std, base.layers, base.output, noise_std, low, high).unwrap()
}

#[test]
fn the_means_match_the_reference_evaluator_on_the_saved_vectors() {
    let policy = OnnxPolicy::from_bytes(MODEL, vec![], vec![], vec![]).unwrap();
    assert_eq!((policy.observation_dim(), policy.action_dim()), (2, 1));
    let (observations, expected) = vectors();
    let means = policy.means(&observations, 5).unwrap();
    assert_eq!(means.len(), expected.len());
    for (got, want) in means.iter().zip(&expected) {
        assert!((*got as f64 - want).abs() < 1e-5, "{got} against the reference {want}");
    }
    // Deterministic without noise: the actions are the means.
    let mut deterministic = policy.clone();
    let actions = deterministic.act(&observations, &mut StdRng::seed_from_u64(0)).unwrap();
    assert_eq!(actions, means);
}

#[test]
fn noise_and_bounds_act_as_for_the_same_inline_mlp() {
    let (noise, low, high) = (vec![0.3], vec![-0.2], vec![0.2]);
    let mut onnx = OnnxPolicy::from_bytes(MODEL, noise.clone(), low.clone(), high.clone()).unwrap();
    let mut mlp = as_mlp(noise, low, high);
    let (observations, _) = vectors();
    let a = onnx.act(&observations, &mut StdRng::seed_from_u64(7)).unwrap();
    let b = mlp.act(&observations, &mut StdRng::seed_from_u64(7)).unwrap();
    assert!(a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-5), "{a:?}\n{b:?}");
    assert!(a.iter().all(|x| x.abs() <= 0.2) && a.iter().any(|x| x.abs() == 0.2), "clipped: {a:?}");
    // Per-row streams: row k's noise from stream k, as the MLP draws it.
    let streams = || (0..5).map(|k| StdRng::seed_from_u64(100 + k)).collect::<Vec<_>>();
    let a = onnx.act_per_row(&observations, &mut streams()).unwrap();
    let b = mlp.act_per_row(&observations, &mut streams()).unwrap();
    assert!(a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-5), "{a:?}\n{b:?}");
}

#[test]
fn what_cannot_be_a_policy_is_refused_with_the_reason() {
    let err = |r: Result<OnnxPolicy, OnnxPolicyError>| r.unwrap_err().to_string();
    assert!(err(OnnxPolicy::from_bytes(b"not onnx", vec![], vec![], vec![]))
        .starts_with("the ONNX model could not be loaded"));
    assert!(
        err(OnnxPolicy::from_bytes(&MODEL[..MODEL.len() / 2], vec![], vec![], vec![])).contains("could not be loaded")
    );
    let e = err(OnnxPolicy::from_bytes(MODEL, vec![0.1, 0.1], vec![], vec![]));
    assert_eq!(e, "noise_std has 2 values, but the ONNX model outputs 1 actions");
    let e = err(OnnxPolicy::from_bytes(MODEL, vec![-1.0], vec![], vec![]));
    assert_eq!(e, "noise_std[0] must be non-negative and finite");
    let e = err(OnnxPolicy::from_bytes(MODEL, vec![], vec![1.0], vec![0.0]));
    assert_eq!(e, "action_low[0] must not exceed action_high[0]");
    let mut policy = OnnxPolicy::from_bytes(MODEL, vec![], vec![], vec![]).unwrap();
    let e = policy.act(&[0.0; 3], &mut StdRng::seed_from_u64(0)).unwrap_err().to_string();
    assert!(e.contains("not a multiple of 2"), "{e}");
}

#[test]
fn the_digest_is_the_sha256_of_the_file() {
    let policy = OnnxPolicy::from_bytes(MODEL, vec![], vec![], vec![]).unwrap();
    assert_eq!(policy.digest(), hex::encode(Sha256::digest(MODEL)));
    assert_eq!(policy.digest().len(), 64);
}
