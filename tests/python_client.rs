//! The Python client (`clients/python`) against the real service: its stubs generated from
//! `proto/` with grpcio-tools, then its example uploads NumPy arrays, trains, and evaluates one
//! policy inline and as a remote NumPy callable, which must agree; the same arrays saved by NumPy
//! as an NPZ file upload to the same dataset and convert offline to MCAP.

use std::process::Command;

use ope_integration_tests as common;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_python_client_uploads_trains_and_evaluates_inline_and_remote() {
    let service = common::start_with_worker().await;
    let client_dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../clients/python");
    let stubs = tempfile::tempdir().expect("temporary folder");
    let address = service.address().to_string();
    let stubs_dir = stubs.path().to_path_buf();
    let output = tokio::task::spawn_blocking(move || {
        let generated = Command::new("python3")
            .arg(format!("{client_dir}/generate.py"))
            .arg("--out")
            .arg(&stubs_dir)
            .output()
            .expect("python3 runs (install the test requirements: pip install -r tests/requirements.txt)");
        assert!(generated.status.success(), "generate.py failed:\n{}", String::from_utf8_lossy(&generated.stderr));
        Command::new("python3")
            .arg(format!("{client_dir}/examples/numpy_workflow.py"))
            .arg(address)
            .arg("--npz")
            .arg(stubs_dir.join("linear-system.npz"))
            .arg("--onnx")
            .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/../crates/onnx/fixtures/linear_gain.onnx"))
            .arg("--hdf5")
            .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/../crates/ingest/fixtures/d4rl_small.hdf5"))
            .env("PYTHONPATH", format!("{}:{client_dir}", stubs_dir.display()))
            .output()
            .expect("python3 runs")
    })
    .await
    .expect("join");
    let stdout = String::from_utf8_lossy(&output.stdout);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "the example failed:\n{stdout}\n{stderr}");
    for needle in [
        "uploaded dataset",
        "2000 steps, 40 episodes",
        "the same statistics",
        "60 steps, 3 episodes",
        "trained model",
        "inline: value",
        "watched again: the same value",
        "remote: value",
        "agree",
        "onnx: value",
        "the same as inline",
    ] {
        assert!(stdout.contains(needle), "missing {needle:?} in:\n{stdout}");
    }
    // The file NumPy wrote converts offline (`bridge-ope convert`) to the dataset the service stored.
    let npz = std::fs::read(stubs.path().join("linear-system.npz")).expect("the example's NPZ file");
    let (mcap, converted) = ope_client::mcap_from_npz(&npz, &Default::default()).expect("convert");
    let read = ope_ingest::read_mcap(&mcap, Default::default()).expect("the converted MCAP reads back");
    assert_eq!(read.dataset, converted);
    assert_eq!((converted.len(), converted.episode_count()), (2000, 40));
    assert!(converted.truncations.iter().filter(|&&t| t).count() == 40 && converted.terminals.iter().all(|&t| !t));
    service.shutdown().await.expect("shutdown");
}
