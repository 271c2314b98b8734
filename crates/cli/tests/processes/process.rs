//! A `bridge-ope` process of a test, with its JSON log, that cannot outlive the test.

use std::{
    fs,
    net::SocketAddr,
    path::PathBuf,
    process::{Child, Command, ExitStatus, Stdio},
    time::{Duration, Instant},
};

pub(crate) const BINARY: &str = env!("CARGO_BIN_EXE_bridge-ope");

/// How long anything the test waits for may take before the test calls it stuck.
pub(crate) const STUCK: Duration = Duration::from_secs(60);

/// A `bridge-ope` process; dropping it kills it with SIGKILL and reaps it, so no child outlives
/// the test, whether it passes or panics.
pub(crate) struct Process {
    child: Child,
    log: PathBuf,
}

impl Process {
    pub(crate) fn spawn(args: &[&str], log: PathBuf) -> Process {
        let stderr = fs::File::create(&log).expect("create the process log");
        let mut command = Command::new(BINARY);
        command.arg("--log-json").args(args).stdin(Stdio::null()).stdout(Stdio::null()).stderr(stderr);
        // The settings of whoever runs the test must not reach the processes.
        for (key, _) in std::env::vars_os() {
            if key.to_string_lossy().starts_with("OPE_") || key.to_string_lossy().starts_with("OTEL_") {
                command.env_remove(key);
            }
        }
        command.env("OPE_LOG", "info");
        Process { child: command.spawn().expect("spawn bridge-ope"), log }
    }

    /// The fields of its log lines (JSON) so far; a line still being written is read at the
    /// next look.
    pub(crate) fn logged(&self) -> Vec<serde_json::Value> {
        let log = fs::read_to_string(&self.log).unwrap_or_default();
        let lines = log.lines().filter_map(|line| serde_json::from_str::<serde_json::Value>(line).ok());
        lines.map(|mut line| line["fields"].take()).collect()
    }

    /// The address the server logged as the one it serves on (it listens on port 0).
    pub(crate) async fn served_address(&mut self) -> SocketAddr {
        let deadline = Instant::now() + STUCK;
        loop {
            let serving = self.logged().into_iter().find_map(|fields| {
                let address = fields["address"].as_str()?;
                let address = address.trim_start_matches("Some(").trim_end_matches(')');
                (fields["message"] == "serving").then(|| address.to_string())
            });
            if let Some(address) = serving {
                return address.parse().unwrap_or_else(|e| panic!("served address {address:?}: {e}"));
            }
            if let Some(status) = self.child.try_wait().expect("look at the server") {
                panic!("the server exited ({status}) before serving: {:?}", self.logged());
            }
            assert!(Instant::now() < deadline, "the server never said where it serves: {:?}", self.logged());
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    }
}

impl Process {
    /// Stops it as an operator does (SIGTERM) and waits for it to exit.
    pub(crate) fn terminate(&mut self) -> ExitStatus {
        let pid = self.child.id().to_string();
        Command::new("kill").args(["-TERM", &pid]).status().expect("run kill");
        let deadline = Instant::now() + STUCK;
        loop {
            if let Some(status) = self.child.try_wait().expect("look at the process") {
                return status;
            }
            assert!(Instant::now() < deadline, "the process did not stop after SIGTERM: {:?}", self.logged());
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Process {
    fn drop(&mut self) {
        // Child::kill is SIGKILL on Unix; an exited child only makes it fail, which is fine.
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
