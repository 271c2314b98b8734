//! The client commands as a script calls them: `--json` prints one JSON document on stdout (API
//! messages in the proto3 JSON mapping), an error is a JSON object on stderr, and the exit status
//! says what failed. Run against a real service on a temporary database.

use std::{path::Path, process::Command};

use serde_json::Value;

const BINARY: &str = env!("CARGO_BIN_EXE_bridge-ope");

/// What one run of the binary left.
struct Ran {
    status: i32,
    stdout: String,
    stderr: String,
}

impl Ran {
    /// The stdout document of a run that must have succeeded.
    fn json(&self) -> Value {
        assert_eq!(self.status, 0, "stderr: {}", self.stderr);
        serde_json::from_str(&self.stdout)
            .unwrap_or_else(|e| panic!("stdout is not one JSON document ({e}): {}", self.stdout))
    }

    /// The stderr error object of a run that must have failed with `status`.
    fn error(&self, status: i32) -> Value {
        assert_eq!(self.status, status, "stdout: {} stderr: {}", self.stdout, self.stderr);
        assert!(self.stdout.is_empty(), "a failed command printed {:?}", self.stdout);
        let error: Value = serde_json::from_str(self.stderr.trim())
            .unwrap_or_else(|e| panic!("stderr is not one JSON object ({e}): {}", self.stderr));
        assert_eq!(error["exitStatus"], status);
        error
    }
}

/// Runs `bridge-ope ARGS` in `dir`, with none of the caller's `OPE_*` settings.
async fn run<S: AsRef<std::ffi::OsStr>>(dir: &Path, args: &[S]) -> Ran {
    let mut command = Command::new(BINARY);
    command.args(args).current_dir(dir);
    for (key, _) in std::env::vars_os() {
        if key.to_string_lossy().starts_with("OPE_") {
            command.env_remove(key);
        }
    }
    let output = tokio::task::spawn_blocking(move || command.output().expect("run bridge-ope")).await.unwrap();
    Ran {
        status: output.status.code().expect("exited"),
        stdout: String::from_utf8(output.stdout).unwrap(),
        stderr: String::from_utf8(output.stderr).unwrap(),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn commands_print_json_and_exit_with_what_failed() {
    let dir = tempfile::tempdir().unwrap();
    let config = ope_service::ServiceConfig {
        database: Some(dir.path().join("db.sqlite").to_str().unwrap().to_owned()),
        listen: "127.0.0.1:0".parse().unwrap(),
        ..Default::default()
    };
    let service = ope_service::start(config).await.unwrap();
    let url = format!("http://{}", service.address());
    let d = dir.path();
    let call = |args: &[&str]| -> Vec<String> {
        args.iter().copied().chain(["--server", url.as_str(), "--json"]).map(String::from).collect()
    };

    let generated =
        run(d, &["--json", "generate", "--out", "lg.mcap", "--policies", "policies", "--episodes", "30"]).await.json();
    assert_eq!(generated["dataset"]["steps"], 1500);
    assert_eq!(generated["policies"].as_array().unwrap().len(), 3);
    assert!(generated["policies"][0]["trueValue"].as_f64().unwrap().is_finite());

    let dataset = run(d, &call(&["upload", "lg.mcap"])).await.json();
    assert_eq!(dataset["id"], "1", "int64 is a string in proto3 JSON");
    assert_eq!(dataset["statistics"]["episodes"], "30");

    let job = run(d, &call(&["train", "--dataset", "1", "--steps", "100", "--hidden", "16", "--watch"])).await.json();
    assert_eq!(job["state"], "JOB_STATE_SUCCEEDED", "enums by name: {job}");
    let model = job["modelId"].as_str().expect("the job's model").to_string();

    let evaluation = run(
        d,
        &call(&[
            "evaluate",
            "--model",
            &model,
            "--policy",
            "policies/strong.json",
            "--horizon",
            "10",
            "--rollouts",
            "100",
        ]),
    )
    .await
    .json();
    assert_eq!(evaluation["state"], "EVALUATION_STATE_SUCCEEDED", "{evaluation}");
    assert!(evaluation["estimate"]["value"].as_f64().unwrap().is_finite());
    let id = evaluation["id"].as_str().unwrap().to_string();
    assert_eq!(run(d, &call(&["evaluation", &id])).await.json(), evaluation, "evaluate prints the stored evaluation");

    for (list, len) in [("datasets", 1), ("jobs", 1), ("models", 1), ("evaluations", 1)] {
        let listed = run(d, &call(&[list])).await.json();
        assert_eq!(listed.as_array().map(Vec::len), Some(len), "{list}: {listed}");
    }
    assert_eq!(run(d, &call(&["model", &model])).await.json()["id"], model.as_str());

    // What failed, by exit status and gRPC code.
    let missing = run(d, &call(&["dataset", "99"])).await.error(4);
    assert_eq!((&missing["code"], &missing["reason"]), (&"NOT_FOUND".into(), &"NOT_FOUND".into()));
    assert!(missing["error"].as_str().unwrap().contains("dataset 99"), "{missing}");
    assert_eq!(run(d, &call(&["delete-dataset", "1"])).await.error(3)["code"], "FAILED_PRECONDITION");
    assert_eq!(run(d, &call(&["cancel-job", "1"])).await.error(3)["code"], "FAILED_PRECONDITION");
    let bad = &call(&["evaluate", "--model", &model, "--policy", "policies/strong.json", "--horizon", "0"]);
    let bad = run(d, bad).await.error(3);
    assert_eq!((&bad["code"], &bad["reason"]), (&"INVALID_ARGUMENT".into(), &"INVALID_FIELD".into()), "{bad}");
    assert_eq!(bad["fieldViolations"][0]["field"], "horizon", "google.rpc.BadRequest crosses the wire: {bad}");
    let no_file = run(d, &call(&["evaluate", "--model", &model, "--policy", "nope.json"])).await.error(1);
    assert!(no_file["error"].as_str().unwrap().contains("nope.json") && no_file.get("code").is_none(), "{no_file}");
    let unreachable = run(d, &["datasets", "--server", "http://127.0.0.1:1", "--json"]).await;
    assert_eq!(unreachable.error(6).get("code"), None, "a connection failure has no gRPC code");
    assert_eq!(run(d, &["datasets", "--server", "not a url", "--json"]).await.error(3).get("code"), None);

    assert_eq!(run(d, &call(&["delete-dataset", "1", "--force"])).await.json()["deleted"], "1");
    assert_eq!(run(d, &call(&["datasets"])).await.json(), serde_json::json!([]));

    // D4RL's own format: an HDF5 file as h5py writes it, uploaded and converted offline.
    let hdf5 = concat!(env!("CARGO_MANIFEST_DIR"), "/../ingest/fixtures/d4rl_small.hdf5");
    let uploaded = run(d, &call(&["upload", hdf5, "--name", "d4rl"])).await.json();
    assert_eq!((&uploaded["statistics"]["steps"], &uploaded["statistics"]["episodes"]), (&"60".into(), &"3".into()));
    assert_eq!(uploaded["statistics"]["hasBehaviorLogProbs"], true, "infos/action_log_probs was read: {uploaded}");
    let converted = run(d, &["--json", "convert", hdf5, "--out", "d4rl.mcap"]).await.json();
    assert_eq!((converted["steps"].as_u64(), converted["episodes"].as_u64()), (Some(60), Some(3)));
    let not_arrays = run(d, &call(&["upload", "d4rl.mcap.missing"])).await.error(1);
    assert!(not_arrays["error"].as_str().unwrap().contains("d4rl.mcap.missing"), "{not_arrays}");

    // Without --json: lines for people, and the error as one line.
    let text = run(d, &["generate", "--out", "again.mcap", "--episodes", "2"]).await;
    assert!(text.stdout.starts_with("wrote again.mcap (100 steps, 2 episodes"), "{}", text.stdout);
    let failed = run(d, &["dataset", "1", "--server", &url]).await;
    assert_eq!(failed.status, 4);
    assert!(
        failed.stderr.starts_with("Error: GetDataset: ") && failed.stderr.lines().count() == 1,
        "{}",
        failed.stderr
    );

    service.shutdown().await.unwrap();
}
