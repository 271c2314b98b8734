//! The Python client (`clients/python`) against the real service: its stubs generated from
//! `proto/` with grpcio-tools, then its example uploads NumPy arrays, trains, and evaluates one
//! policy inline and as a remote NumPy callable, which must agree.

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
            .env("PYTHONPATH", format!("{}:{client_dir}", stubs_dir.display()))
            .output()
            .expect("python3 runs")
    })
    .await
    .expect("join");
    let stdout = String::from_utf8_lossy(&output.stdout);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "the example failed:\n{stdout}\n{stderr}");
    for needle in ["uploaded dataset", "2000 steps, 40 episodes", "trained model", "inline: value", "remote: value", "agree"]
    {
        assert!(stdout.contains(needle), "missing {needle:?} in:\n{stdout}");
    }
    service.shutdown().await.expect("shutdown");
}
