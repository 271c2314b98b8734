//! Where and when a run happened, and how much memory it took.

use serde::{Deserialize, Serialize};

/// The machine a run used, from `/proc/cpuinfo`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Machine {
    /// The CPU's model name.
    pub cpu: String,
    /// Logical cores.
    pub cores: usize,
    /// Total memory in GiB, from `/proc/meminfo`.
    pub memory_gib: Option<f64>,
    /// Load average over 1, 5 and 15 minutes when the run started (other work on the machine
    /// slows the timings).
    #[serde(default)]
    pub load_average: Option<[f64; 3]>,
}

impl Machine {
    /// Reads the CPU model, core count and memory of this machine.
    pub fn detect() -> Machine {
        let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
        let cpu = cpuinfo
            .lines()
            .find_map(|l| {
                l.strip_prefix("model name").and_then(|r| r.split_once(':')).map(|(_, v)| v.trim().to_string())
            })
            .unwrap_or_else(|| "unknown".into());
        let processors = cpuinfo.lines().filter(|l| l.starts_with("processor")).count();
        let cores = if processors > 0 {
            processors
        } else {
            std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
        };
        let meminfo = std::fs::read_to_string("/proc/meminfo").unwrap_or_default();
        let memory_gib = kib_field(&meminfo, "MemTotal:").map(|k| k / (1024.0 * 1024.0));
        let loadavg = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
        let loads: Vec<f64> = loadavg.split_whitespace().take(3).filter_map(|v| v.parse().ok()).collect();
        let load_average = <[f64; 3]>::try_from(loads).ok();
        Machine { cpu, cores, memory_gib, load_average }
    }
}

/// A `Name:   1234 kB` field of a `/proc` file, in KiB.
fn kib_field(text: &str, name: &str) -> Option<f64> {
    text.lines()
        .find_map(|l| l.strip_prefix(name))
        .and_then(|r| r.split_whitespace().next())
        .and_then(|v| v.parse().ok())
}

/// This process's peak resident memory (VmHWM) in MiB; `None` off Linux.
pub fn peak_memory_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    kib_field(&status, "VmHWM:").map(|k| k / 1024.0)
}

/// The binary as the repository builds it (`cargo build --release -p ope-bench`).
const BINARY: &str = "target/release/bench-ope";

/// The command line of this process, arguments separated by spaces, its program named as the
/// repository builds it: a report's commands then re-run from a checkout whatever copy of the
/// binary ran them.
pub fn command_line() -> String {
    rerunnable(&std::env::args().collect::<Vec<_>>().join(" "))
}

/// `command` (a recorded bench command line) with its program named as the repository builds it;
/// runs recorded before [`command_line`] did so keep the path that ran them.
pub fn rerunnable(command: &str) -> String {
    match command.split_once(' ') {
        Some((program, args)) if program.rsplit('/').next().is_some_and(|name| name.starts_with("bench-ope")) => {
            format!("{BINARY} {args}")
        }
        _ => command.to_string(),
    }
}

/// The thread settings that change the timings: `RAYON_NUM_THREADS` and `OPE_SAMPLER_THREADS`.
pub fn thread_settings() -> String {
    ["RAYON_NUM_THREADS", "OPE_SAMPLER_THREADS"]
        .iter()
        .map(|k| format!("{k}={}", std::env::var(k).unwrap_or_else(|_| "unset".into())))
        .collect::<Vec<_>>()
        .join(" ")
}

/// Today's date in UTC as `YYYY-MM-DD`.
pub fn today_utc() -> String {
    let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs());
    let (y, m, d) = civil_from_days((secs / 86_400) as i64);
    format!("{y:04}-{m:02}-{d:02}")
}

/// The proleptic Gregorian date of a day count since 1970-01-01 (Howard Hinnant's algorithm).
fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    (yoe + era * 400 + i64::from(m <= 2), m, d)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dates() {
        assert_eq!(civil_from_days(0), (1970, 1, 1));
        assert_eq!(civil_from_days(19_723), (2024, 1, 1));
        assert_eq!(civil_from_days(11_016), (2000, 2, 29));
    }

    #[test]
    fn reads_proc_fields() {
        assert_eq!(kib_field("VmPeak:\t  100 kB\nVmHWM:\t   2048 kB\n", "VmHWM:"), Some(2048.0));
        assert!(peak_memory_mib().is_some_and(|m| m > 0.0));
        assert!(Machine::detect().cores >= 1);
    }

    #[test]
    fn recorded_commands_name_the_binary_the_repository_builds() {
        assert_eq!(rerunnable("/work/runs/bench-ope-s17 run --seed 0"), "target/release/bench-ope run --seed 0");
        assert_eq!(
            rerunnable("./target/release/bench-ope report --out B.md"),
            "target/release/bench-ope report --out B.md"
        );
        // Not a bench command: kept as it is.
        assert_eq!(rerunnable("cargo bench -p ope-bridge"), "cargo bench -p ope-bridge");
    }
}
