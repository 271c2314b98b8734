//! README.md's grpcurl section, run as written: every `grpcurl` command of its `sh` blocks, in
//! order, by bash, against a fresh service, with `tests/grpcurl.py` (a reflection-only stand-in
//! for grpcurl, which CI cannot install) first on the PATH. Each call must end as the README says
//! it does, so the documented sequence cannot drift from the service.

use std::{path::Path, process::Command};

use ope_integration_tests as common;

/// The `sh` blocks between the grpcurl heading and the next section.
fn readme_grpcurl_blocks() -> String {
    let readme = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../README.md")).expect("README.md");
    let section = readme.split("### With grpcurl").nth(1).expect("a grpcurl section");
    let section = section.split("\n## ").next().unwrap();
    let mut script = String::new();
    let mut in_block = false;
    for line in section.lines() {
        match (in_block, line.starts_with("```")) {
            (false, true) => in_block = line == "```sh",
            (true, true) => in_block = false,
            (true, false) => {
                script.push_str(line);
                script.push('\n');
            }
            (false, false) => {}
        }
    }
    script
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_readme_grpcurl_sequence_runs_as_documented() {
    let service = common::start_with_worker().await;
    let script = readme_grpcurl_blocks().replace("localhost:50051", &service.address().to_string());
    assert!(script.matches("grpcurl ").count() >= 15, "the README lost its grpcurl commands:\n{script}");

    let dir = tempfile::tempdir().unwrap();
    let shim = dir.path().join("grpcurl");
    let stand_in = concat!(env!("CARGO_MANIFEST_DIR"), "/grpcurl.py");
    std::fs::write(&shim, format!("#!/bin/sh\nexec python3 {stand_in} \"$@\"\n")).unwrap();
    std::fs::set_permissions(&shim, std::os::unix::fs::PermissionsExt::from_mode(0o755)).unwrap();
    let log = dir.path().join("calls.jsonl");
    let path = format!("{}:{}", dir.path().display(), std::env::var("PATH").unwrap_or_default());
    let (log_path, dir_path) = (log.clone(), dir.path().to_path_buf());
    let output = tokio::task::spawn_blocking(move || {
        Command::new("bash")
            .arg("-c")
            .arg(&script)
            .env("PATH", path)
            .env("GRPCURL_LOG", &log_path)
            .current_dir(dir_path)
            .output()
    })
    .await
    .unwrap()
    .expect("bash runs");
    let stdout = String::from_utf8_lossy(&output.stdout);
    let stderr = String::from_utf8_lossy(&output.stderr);

    let calls = calls(&log);
    let outcomes: Vec<(String, String)> =
        calls.iter().map(|c| (target(c), c["code"].as_str().unwrap().to_string())).collect();
    let expected = [
        ("list", "OK"),
        ("describe", "OK"),
        ("grpc.health.v1.Health/Check", "OK"),
        ("ope.v1.DatasetService/UploadDataset", "OK"),
        ("ope.v1.TrainingService/CreateTrainingJob", "OK"),
        ("ope.v1.TrainingService/WatchJob", "OK"),
        ("ope.v1.TrainingService/CreateTrainingJob", "OK"),
        ("ope.v1.EvaluationService/EvaluatePolicy", "OK"),
        ("ope.v1.EvaluationService/WatchEvaluation", "OK"),
        // "one that has finished, as this one has, answers FAILED_PRECONDITION"
        ("ope.v1.EvaluationService/CancelEvaluation", "FAILED_PRECONDITION"),
        ("ope.v1.EvaluationService/EvaluatePolicy", "OK"),
        ("ope.v1.EvaluationService/EvaluatePolicy", "OK"),
        ("ope.v1.TrainingService/GetModel", "OK"),
        ("ope.v1.TrainingService/CreateTrainingJob", "OK"),
        ("ope.v1.TrainingService/WatchJob", "OK"),
        ("ope.v1.EvaluationService/EvaluatePolicy", "OK"),
        ("ope.v1.EvaluationService/EvaluatePolicySet", "OK"),
        ("ope.v1.EvaluationService/GetEvaluation", "OK"),
        // "fewer than 2 for validation, so this answers FAILED_PRECONDITION"
        ("ope.v1.EvaluationService/EvaluatePolicy", "FAILED_PRECONDITION"),
        ("ope.v1.TrainingService/CreateTrainingJob", "OK"),
    ];
    let expected: Vec<(String, String)> = expected.iter().map(|(m, c)| (m.to_string(), c.to_string())).collect();
    assert_eq!(outcomes, expected, "stdout:\n{stdout}\nstderr:\n{stderr}\ncalls:\n{calls:#?}");

    // What the README's comments promise of the answers.
    assert!(stdout.contains("ope.v1.EvaluationService") && stdout.contains("rpc EvaluatePolicy"), "{stdout}");
    let last = |c: &serde_json::Value| c["responses"].as_array().and_then(|r| r.last()).cloned().unwrap_or_default();
    let final_job = |i: usize| last(&calls[i])["job"].clone();
    assert_eq!(final_job(5)["state"], "JOB_STATE_SUCCEEDED", "the Gaussian job: {}", calls[5]);
    assert_eq!(final_job(14)["state"], "JOB_STATE_SUCCEEDED", "the FQE job: {}", calls[14]);
    assert_eq!(final_job(14)["modelId"], "3", "the README names the FQE model 3");
    let estimate = last(&calls[7])["estimate"].clone();
    assert!(estimate["value"].as_f64().is_some() && estimate["interval"].is_object(), "{estimate}");
    let distribution = last(&calls[10])["estimate"]["returnDistribution"].clone();
    assert_eq!(distribution["quantiles"].as_array().map(Vec::len), Some(3), "{distribution}");
    let importance = last(&calls[11])["estimate"]["importance"].clone();
    assert!(importance["behaviorFit"].is_object(), "propensities were fitted: {}", calls[11]);
    assert_eq!(last(&calls[15])["estimate"]["estimator"], "fqe", "{}", calls[15]);
    let ranked = last(&calls[16])["estimate"]["policies"].as_array().map(Vec::len);
    assert_eq!(ranked, Some(3), "{}", calls[16]);
    let set_id = last(&calls[16])["evaluationId"].clone();
    assert_eq!(set_id, "5", "the README names the set evaluation 5: {}", calls[16]);
    let stored = last(&calls[17]);
    assert_eq!(stored["policySet"]["policies"].as_array().map(Vec::len), Some(3), "{stored}");
    service.shutdown().await.expect("shutdown");
}

/// The calls the stand-in logged, in order.
fn calls(log: &Path) -> Vec<serde_json::Value> {
    let text = std::fs::read_to_string(log).unwrap_or_default();
    text.lines().map(|line| serde_json::from_str(line).expect("a JSON log line")).collect()
}

/// `list`, `describe`, or the method a call named.
fn target(call: &serde_json::Value) -> String {
    match call["method"].as_str() {
        Some(method) => method.trim_start_matches('/').to_string(),
        None => call["command"].as_str().unwrap().to_string(),
    }
}
