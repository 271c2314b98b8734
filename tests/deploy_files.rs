//! The deployment files (`deploy/`) are checked without a cluster or a container engine:
//! `tests/validate_deploy.py` validates the Kubernetes manifests against the API schemas
//! (kubernetes-validate, strict) and cross-checks every file's variables, paths and ports
//! against what the service reads.

use std::process::Command;

#[test]
fn the_deployment_files_are_valid_and_name_only_what_the_service_reads() {
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/validate_deploy.py");
    let output = Command::new("python3")
        .arg(script)
        .output()
        .expect("python3 runs (install the test requirements: pip install -r tests/requirements.txt)");
    let stdout = String::from_utf8_lossy(&output.stdout);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "deployment checks failed:\n{stdout}\n{stderr}");
    for needle in ["StatefulSet/bridge-ope is valid Kubernetes", "Service/bridge-ope is valid", "Prometheus scrapes"] {
        assert!(stdout.contains(needle), "missing {needle:?} in:\n{stdout}");
    }
}
