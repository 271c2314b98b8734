//! The Markdown report: per run (mode), the median over tasks, per-task tables and plots, the
//! CDSB-versus-Gaussian verdict and the sampler speed checks.

use std::{collections::HashMap, fmt::Write, path::Path};

use crate::{
    plot_task, rerunnable, score::median, BenchError, BenchResults, EstimatorResult, Metrics, Mode, SettingResult,
    SpeedResult,
};

/// The load average at the start, as text.
fn load(m: &crate::Machine) -> String {
    m.load_average.map_or(String::new(), |[a, b, c]| format!(", load average {a:.2} / {b:.2} / {c:.2} at the start"))
}

fn opt(x: Option<f64>, digits: usize) -> String {
    x.map_or("n/a".into(), |v| format!("{v:.digits$}"))
}

/// The file name of a task's plot for one run, before [`plot_names`] tells apart runs that would
/// share it.
fn plot_name(task: &str, run: &BenchResults) -> String {
    let safe: String = task
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.' { c } else { '_' })
        .collect();
    // Runs of one mode with different estimators must not overwrite each other's plots.
    let estimators: Vec<&str> = run
        .tasks
        .iter()
        .filter(|t| t.task == task)
        .flat_map(|t| t.estimators.iter().map(|e| e.estimator.as_str()))
        .collect();
    // Nor runs that differ in the seed alone (seed 0 keeps the names of earlier reports).
    let seed = if run.seed == 0 { String::new() } else { format!("-seed{}", run.seed) };
    format!("{safe}-{}-{}{seed}", run.mode.as_str(), estimators.join("_"))
}

/// The plot file of every task of every run, indexed like `runs[i].tasks[j]`. Runs that differ
/// only in settings their rows do not name (a rerun with a fixed sampler, say) would share a
/// name; the second and later of them get `-2`, `-3`, … so that each section shows its own plot.
fn plot_names(runs: &[BenchResults]) -> Vec<Vec<String>> {
    let mut seen: HashMap<String, usize> = HashMap::new();
    runs.iter()
        .map(|run| {
            run.tasks
                .iter()
                .map(|t| {
                    let base = plot_name(&t.task, run);
                    let count = seen.entry(base.clone()).or_insert(0);
                    *count += 1;
                    match *count {
                        1 => format!("{base}.svg"),
                        n => format!("{base}-{n}.svg"),
                    }
                })
                .collect()
        })
        .collect()
}

fn metrics_header(out: &mut String) {
    out.push_str("| estimator | NAE mean | NAE median | clipped AE | abs. error mean | abs. error median | Spearman | regret@1 | regret@5 | coverage | width / R |\n");
    out.push_str("|---|---|---|---|---|---|---|---|---|---|---|\n");
}

fn metrics_row(out: &mut String, name: &str, m: &Metrics) {
    let _ = writeln!(
        out,
        "| {name} | {:.3} | {:.3} | {:.3} | {:.4} | {:.4} | {} | {:.3} | {:.3} | {:.2} | {:.3} |",
        m.nae_mean,
        m.nae_median,
        m.nae_clipped_mean,
        m.abs_error_mean,
        m.abs_error_median,
        opt(m.spearman, 2),
        m.regret_at_1,
        m.regret_at_5,
        m.coverage,
        m.mean_normalised_width
    );
}

/// The median over tasks of each metric, per estimator, for the primary or the secondary setting.
fn median_table(out: &mut String, run: &BenchResults, pick: fn(&EstimatorResult) -> Option<&SettingResult>) {
    let mut names: Vec<&str> = Vec::new();
    for e in run.tasks.iter().flat_map(|t| &t.estimators) {
        if !names.contains(&e.estimator.as_str()) {
            names.push(&e.estimator);
        }
    }
    out.push_str(
        "| estimator | NAE mean | NAE median | clipped AE | Spearman | regret@1 | regret@5 | coverage | width / R |\n",
    );
    out.push_str("|---|---|---|---|---|---|---|---|---|\n");
    for name in names {
        let ms: Vec<&Metrics> = run
            .tasks
            .iter()
            .flat_map(|t| &t.estimators)
            .filter(|e| e.estimator == name)
            .filter_map(|e| pick(e).map(|s| &s.metrics))
            .collect();
        if ms.is_empty() {
            continue;
        }
        let med = |f: fn(&Metrics) -> f64| median(&ms.iter().map(|m| f(m)).collect::<Vec<_>>());
        let rhos: Vec<f64> = ms.iter().filter_map(|m| m.spearman).collect();
        let _ = writeln!(
            out,
            "| {name} ({} tasks) | {:.3} | {:.3} | {:.3} | {} | {:.3} | {:.3} | {:.2} | {:.3} |",
            ms.len(),
            med(|m| m.nae_mean),
            med(|m| m.nae_median),
            med(|m| m.nae_clipped_mean),
            opt((!rhos.is_empty()).then(|| median(&rhos)), 2),
            med(|m| m.regret_at_1),
            med(|m| m.regret_at_5),
            med(|m| m.coverage),
            med(|m| m.mean_normalised_width)
        );
    }
    out.push_str("\nEach column is the median of the per-task figures; absolute errors are in each task's own unit and are given per task only.\n\n");
}

/// Mean and (sample) standard deviation.
fn mean_sd(xs: &[f64]) -> (f64, f64) {
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    let var = if xs.len() > 1 { xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0) } else { 0.0 };
    (mean, var.sqrt())
}

/// Reference figures measured outside this service, for the seed tables of full mode: simple
/// PyTorch and NumPy implementations on the same development data and the same 2-core machine
/// (H = 200, γ = 1, nine targets per task; `docs/scoring.md` has the conventions): `(task,
/// estimator, NAE, Spearman)`. Diff-MB is DSM only: residual MLP 256 × 3 blocks, VE σ 0.01..18, 10k
/// steps of batch 512, Euler–Maruyama N = 50; MB-Gauss the Kostrikov & Nachum Gaussian recipe;
/// PDWIS per-decision weighted importance sampling in NumPy.
const PYTORCH_REFERENCES: &[(&str, &str, f64, f64)] = &[
    ("HalfCheetah-v5", "NumPy PDWIS", 0.161, 0.87),
    ("Hopper-v5", "NumPy PDWIS", 0.172, 0.43),
    ("Pendulum-v1", "NumPy PDWIS", 1.690, 0.98),
    ("HalfCheetah-v5", "PyTorch Diff-MB (DSM only)", 0.273, 0.87),
    ("HalfCheetah-v5", "PyTorch MB-Gauss", 0.224, 0.90),
    ("Hopper-v5", "PyTorch Diff-MB (DSM only)", 0.041, 0.90),
    ("Hopper-v5", "PyTorch MB-Gauss", 0.228, 0.15),
    ("Pendulum-v1", "PyTorch Diff-MB (DSM only)", 0.068, 0.97),
    ("Pendulum-v1", "PyTorch MB-Gauss", 0.061, 0.98),
];

/// The paper's CDSB row (Table 2, median absolute error in its per-step unit at γ = 0.99): on
/// the RL Unplugged datasets of the DeepMind control suite, not this data, so only a scale.
const PAPER_CDSB: &[(&str, f64)] = &[("HalfCheetah-v5", 1.276), ("Hopper-v5", 1.0405)];

/// Every mode's runs summarised over their training seeds: per task and estimator, NAE mean ± sd
/// over the seeds that estimator was run with and the seeds' mean Spearman, regret@1 and coverage
/// of the primary setting, beside the PyTorch references in full mode; and the paper's unit where
/// the runs scored it. Where two runs hold the same estimator, task and seed, the one listed first
/// counts (list the newer run first). Quick-mode rows need two seeds; full-mode rows are shown
/// with one, since those runs are few and long.
fn seeds_section(out: &mut String, runs: &[BenchResults]) {
    let mut modes: Vec<Mode> = Vec::new();
    for run in runs {
        if !modes.contains(&run.mode) {
            modes.push(run.mode);
        }
    }
    for mode in modes {
        let members: Vec<&BenchResults> = runs.iter().filter(|r| r.mode == mode).collect();
        let mut names: Vec<String> = Vec::new();
        for e in members.iter().flat_map(|r| &r.tasks).flat_map(|t| &t.estimators) {
            if !names.contains(&e.estimator) {
                names.push(e.estimator.clone());
            }
        }
        let mut seeds: Vec<u64> = members.iter().map(|r| r.seed).collect();
        seeds.sort_unstable();
        seeds.dedup();
        if seeds.len() < 2 {
            continue;
        }
        let min_seeds = if mode == Mode::Full { 1 } else { 2 };
        let _ = writeln!(
            out,
            "## {} mode over training seeds {}\n",
            mode.as_str(),
            seeds.iter().map(u64::to_string).collect::<Vec<_>>().join(", ")
        );
        let _ = writeln!(
            out,
            "Primary setting, each estimator over the seeds it was run with; each run's own section below \
             has the details and its command.\n"
        );
        out.push_str(
            "| task | estimator | NAE mean ± sd over seeds | Spearman (mean) | regret@1 (mean) | coverage (mean) | width / R (mean) |\n",
        );
        out.push_str("|---|---|---|---|---|---|---|\n");
        let mut tasks: Vec<&str> = Vec::new();
        for t in members.iter().flat_map(|r| &r.tasks) {
            if !tasks.contains(&t.task.as_str()) {
                tasks.push(&t.task);
            }
        }
        let per_seed = |task: &str, name: &str, pick: fn(&EstimatorResult) -> Option<&SettingResult>| {
            let mut seen: Vec<u64> = Vec::new();
            let mut found = Vec::new();
            for run in &members {
                let result = run
                    .tasks
                    .iter()
                    .filter(|t| t.task == task)
                    .flat_map(|t| &t.estimators)
                    .find(|e| e.estimator == name);
                if let Some(setting) = result.and_then(pick) {
                    if !seen.contains(&run.seed) {
                        seen.push(run.seed);
                        found.push(setting.metrics.clone());
                    }
                }
            }
            found
        };
        let mut per_estimator: Vec<(String, Vec<f64>)> = names.iter().map(|n| (n.clone(), Vec::new())).collect();
        for &task in &tasks {
            for (name, task_means) in per_estimator.iter_mut() {
                let ms = per_seed(task, name, |e| Some(&e.primary));
                if ms.len() < min_seeds {
                    continue;
                }
                let (nae, sd) = mean_sd(&ms.iter().map(|m| m.nae_mean).collect::<Vec<_>>());
                let rhos: Vec<f64> = ms.iter().filter_map(|m| m.spearman).collect();
                let of = |f: fn(&Metrics) -> f64| mean_sd(&ms.iter().map(f).collect::<Vec<_>>()).0;
                let _ = writeln!(
                    out,
                    "| {task} | {name} ({}) | {} | {} | {:.3} | {:.2} | {:.2} |",
                    seed_count(ms.len()),
                    mean_pm_sd(nae, sd, ms.len()),
                    opt((!rhos.is_empty()).then(|| mean_sd(&rhos).0), 2),
                    of(|m| m.regret_at_1),
                    of(|m| m.coverage),
                    of(|m| m.mean_normalised_width)
                );
                task_means.push(nae);
            }
            if mode == Mode::Full {
                for (_, reference, nae, rho) in PYTORCH_REFERENCES.iter().filter(|r| r.0 == task) {
                    let _ = writeln!(out, "| {task} | {reference} (reference, one run) | {nae:.3} | {rho:.2} | | | |");
                }
            }
        }
        for (name, task_means) in per_estimator.iter().filter(|(_, v)| !v.is_empty()) {
            let _ = writeln!(
                out,
                "| median over {} | {name} | {:.3} | | | | |",
                tasks_count(task_means.len()),
                median(task_means)
            );
        }
        if mode == Mode::Full {
            out.push_str(
                "\nThe PyTorch and NumPy references are simple implementations measured once on the same data \
                 and machine (Diff-MB: DSM only, residual MLP 256 × 3, 10k steps of batch 512, Euler–Maruyama \
                 N = 50; MB-Gauss: the Kostrikov & Nachum Gaussian recipe; PDWIS: per-decision weighted \
                 importance sampling). The service's `pdwis`, `wis` and `dr` rows score the eight \
                 stochastic targets (importance sampling cannot weight the deterministic `base_noise0.0`); \
                 their range R is still that of all nine, as for every other row.\n",
            );
        }
        out.push('\n');
        let scored_paper_unit =
            members.iter().flat_map(|r| &r.tasks).flat_map(|t| &t.estimators).any(|e| e.secondary.is_some());
        if !scored_paper_unit {
            continue;
        }
        out.push_str(
            "Paper unit (per-step (1 − γ) Σ γ^t r_t, γ = 0.99, H = time limit), over the same seeds:\n\n\
             | task | estimator | median abs. error mean ± sd | NAE mean ± sd | Spearman (mean) |\n|---|---|---|---|---|\n",
        );
        for &task in &tasks {
            for name in &names {
                let ms = per_seed(task, name, |e| e.secondary.as_ref());
                if ms.len() < min_seeds {
                    continue;
                }
                let (mae, mae_sd) = mean_sd(&ms.iter().map(|m| m.abs_error_median).collect::<Vec<_>>());
                let (nae, nae_sd) = mean_sd(&ms.iter().map(|m| m.nae_mean).collect::<Vec<_>>());
                let rhos: Vec<f64> = ms.iter().filter_map(|m| m.spearman).collect();
                let _ = writeln!(
                    out,
                    "| {task} | {name} ({}) | {} | {} | {} |",
                    seed_count(ms.len()),
                    mean_pm_sd(mae, mae_sd, ms.len()),
                    mean_pm_sd(nae, nae_sd, ms.len()),
                    opt((!rhos.is_empty()).then(|| mean_sd(&rhos).0), 2)
                );
            }
            for (_, mae) in PAPER_CDSB.iter().filter(|p| p.0 == task) {
                let _ = writeln!(
                    out,
                    "| {task} | the paper's CDSB (Table 2; RL Unplugged data, not this) | {mae:.3} | | |"
                );
            }
        }
        out.push('\n');
    }
}

/// "1 task", "3 tasks".
fn tasks_count(n: usize) -> String {
    if n == 1 {
        "1 task".into()
    } else {
        format!("{n} tasks")
    }
}

/// "1 seed", "3 seeds".
fn seed_count(n: usize) -> String {
    if n == 1 {
        "1 seed".into()
    } else {
        format!("{n} seeds")
    }
}

/// "0.325 ± 0.012" over `n` seeds; the mean alone for one seed, which has no spread.
fn mean_pm_sd(mean: f64, sd: f64, n: usize) -> String {
    if n == 1 {
        format!("{mean:.3}")
    } else {
        format!("{mean:.3} ± {sd:.3}")
    }
}

/// Says, per task, whether CDSB beat the Gaussian model on NAE and Spearman, with the figures.
fn verdict(out: &mut String, run: &BenchResults) {
    let mut lines = Vec::new();
    for t in &run.tasks {
        let find = |k: &str| t.estimators.iter().find(|e| e.estimator == k);
        let (Some(g), Some(c)) = (find("gaussian"), find("cdsb")) else {
            continue;
        };
        let (gm, cm) = (&g.primary.metrics, &c.primary.metrics);
        let better_nae = cm.nae_mean < gm.nae_mean;
        let better_rank = match (cm.spearman, gm.spearman) {
            (Some(c), Some(g)) => c > g,
            (Some(_), None) => true,
            _ => false,
        };
        let verdict = match (better_nae, better_rank) {
            (true, true) => "CDSB is better than Gaussian",
            (true, false) => "CDSB has the lower error but **does not rank better** than Gaussian",
            (false, true) => "CDSB ranks better but **does not have a lower error** than Gaussian",
            (false, false) => "**CDSB is not better than Gaussian**",
        };
        lines.push(format!(
            "- {}: {verdict}: NAE {:.3} vs {:.3}, Spearman {} vs {}, coverage {:.2} vs {:.2} (CDSB vs Gaussian).",
            t.task,
            cm.nae_mean,
            gm.nae_mean,
            opt(cm.spearman, 2),
            opt(gm.spearman, 2),
            cm.coverage,
            gm.coverage
        ));
    }
    if !lines.is_empty() {
        out.push_str("### CDSB against Gaussian (primary setting)\n\n");
        for l in lines {
            out.push_str(&l);
            out.push('\n');
        }
        out.push('\n');
    }
}

/// The resolved configuration of each model-based estimator in a run, from its first task.
fn estimator_configs(run: &BenchResults) -> Vec<(String, String)> {
    let mut seen: Vec<(String, String)> = Vec::new();
    for e in run.tasks.iter().flat_map(|t| &t.estimators) {
        if let Some(training) = e.training.as_ref().filter(|_| !seen.iter().any(|(n, _)| n == &e.estimator)) {
            seen.push((e.estimator.clone(), training.config.to_string()));
        }
    }
    seen
}

fn run_section(out: &mut String, run: &BenchResults, plots: &[String]) {
    let m = &run.machine;
    let _ = writeln!(out, "## {} mode ({})\n", run.mode.as_str(), run.date);
    let _ = writeln!(out, "- command: `{}`", rerunnable(&run.command));
    let _ = writeln!(
        out,
        "- machine: {} ({} cores, {} GiB memory){}; {}",
        m.cpu,
        m.cores,
        opt(m.memory_gib, 1),
        load(m),
        run.threads
    );
    let _ = writeln!(out, "- service: {}; whole run {:.0} s", run.server, run.wall_s);
    if let Some(e) = run.tasks.iter().flat_map(|t| &t.estimators).find(|e| e.primary.rollouts > 0) {
        let _ = writeln!(out, "- {} rollouts per policy (model-based)", e.primary.rollouts);
    }
    let _ = writeln!(out, "- primary setting H = min(200, time limit), γ = 1, return units");
    let mut sources: Vec<&str> = run
        .tasks
        .iter()
        .flat_map(|t| &t.estimators)
        .flat_map(|e| &e.primary.policies)
        .map(|p| p.interval_source.as_str())
        .collect();
    sources.sort_unstable();
    sources.dedup();
    let _ = writeln!(out, "- intervals account for: {}", sources.join(", "));
    out.push_str("\n<details><summary>Model configurations as the service resolved them</summary>\n\n");
    for (name, config) in estimator_configs(run) {
        let _ = writeln!(out, "{name}:\n\n```json\n{config}\n```\n");
    }
    out.push_str("</details>\n");
    out.push('\n');
    out.push_str("### Median over tasks (primary setting)\n\n");
    median_table(out, run, |e| Some(&e.primary));
    if run.tasks.iter().flat_map(|t| &t.estimators).any(|e| e.secondary.is_some()) {
        out.push_str("### Median over tasks (paper unit: per-step (1 − γ) Σ γ^t r_t, γ = 0.99, H = time limit)\n\n");
        median_table(out, run, |e| e.secondary.as_ref());
    } else {
        out.push_str("The paper-unit metric (γ = 0.99 over the time limit) was skipped in this mode.\n\n");
    }
    verdict(out, run);

    for (task_index, t) in run.tasks.iter().enumerate() {
        let d = &t.dataset;
        let _ = writeln!(
            out,
            "### {}{} (time limit {})\n\nDataset: {} steps, {} episodes ({} terminal, {} truncated), observation/action dims {}/{}, uploaded in {:.1} s.\n",
            t.task,
            if t.env_id == t.task { String::new() } else { format!(" ({})", t.env_id) },
            t.time_limit,
            d.steps, d.episodes, d.terminal_episodes, d.truncated_episodes, d.observation_dim, d.action_dim, d.upload_wall_s
        );
        if let Some(e) = t.estimators.first() {
            let _ = writeln!(
                out,
                "Primary setting: H = {}, γ = {}, {} units.\n",
                e.primary.horizon, e.primary.gamma, e.primary.unit
            );
        }
        metrics_header(out);
        for e in &t.estimators {
            metrics_row(out, &e.estimator, &e.primary.metrics);
        }
        for e in t.estimators.iter().filter(|e| !e.primary.skipped.is_empty()) {
            let names: Vec<&str> = e.primary.skipped.iter().map(|s| s.policy.as_str()).collect();
            let _ = writeln!(
                out,
                "\n{} is scored over {} of {} targets: it cannot evaluate {} ({})",
                e.estimator,
                e.primary.policies.len(),
                e.primary.policies.len() + names.len(),
                names.join(", "),
                e.primary.skipped[0].reason
            );
        }
        if t.estimators.iter().any(|e| e.secondary.is_some()) {
            out.push_str(
                "\nPaper unit (per-step, γ = 0.99, H = time limit; truth = 0.01 × values[time limit][0.99]):\n\n",
            );
            metrics_header(out);
            for e in &t.estimators {
                if let Some(s) = &e.secondary {
                    metrics_row(out, &e.estimator, &s.metrics);
                }
            }
        }
        out.push_str("\nCost:\n\n| estimator | training wall s | examples/s | evaluation wall s (primary, all targets) | transitions/s | peak memory MiB |\n|---|---|---|---|---|---|\n");
        for e in &t.estimators {
            let (wall, rate) = e.training.as_ref().map_or(("none".into(), "–".into()), |t| {
                (format!("{:.1}", t.wall_s), format!("{:.0}", t.examples_per_s))
            });
            let _ = writeln!(
                out,
                "| {} | {wall} | {rate} | {:.1} | {:.0} | {} |",
                e.estimator,
                e.primary.evaluation.server_wall_s,
                e.primary.evaluation.transitions_per_s,
                opt(e.peak_memory_mib, 0)
            );
        }
        self_check_table(out, t);
        out.push_str("\nPer policy (estimate [95% interval], the share of model rollouts that the model terminated where any did, and the share of sampled states outside the box of logged states that leaves 1% of them outside, beside the logged states' own share):\n\n| policy | true ± se |");
        for e in &t.estimators {
            let _ = write!(out, " {} |", e.estimator);
        }
        out.push_str("\n|---|---|");
        out.push_str(&"---|".repeat(t.estimators.len()));
        out.push('\n');
        for p in crate::plot::targets(t) {
            let _ = write!(out, "| {} | {:.3} ± {:.3} |", p.policy, p.truth, p.truth_se);
            for e in &t.estimators {
                let Some(q) = e.primary.policies.iter().find(|q| q.policy == p.policy) else {
                    out.push_str(" not evaluable |");
                    continue;
                };
                let mut ends = match &q.importance {
                    Some(w) => format!(" · ESS {:.1}", w.effective_sample_size),
                    None if q.termination_rate > 0.0 => {
                        format!(" · {:.0}% of rollouts terminated", 100.0 * q.termination_rate)
                    }
                    None => String::new(),
                };
                if let Some((model, logged)) = q.states_outside_data {
                    let _ =
                        write!(ends, " · {:.1}% of states off the data ({:.1}% logged)", 100.0 * model, 100.0 * logged);
                }
                let _ = write!(out, " {:.3} [{:.3}, {:.3}]{ends} |", q.estimate, q.ci_low, q.ci_high);
            }
            out.push('\n');
        }
        let _ = writeln!(out, "\n![{} estimates against true values](benchmarks/{})\n", t.task, plots[task_index]);
    }
}

/// The models' self-checks on their validation episodes (stored in the training metrics; see
/// `ope_estimators::SelfCheck`), where the run recorded them: what a user sees without ground
/// truth, beside the scores above that need it.
fn self_check_table(out: &mut String, t: &crate::TaskResult) {
    let checks: Vec<(&str, &serde_json::Value)> = t
        .estimators
        .iter()
        .filter_map(|e| Some((e.estimator.as_str(), e.training.as_ref()?.metrics.get("self_check")?)))
        .collect();
    if checks.is_empty() {
        return;
    }
    out.push_str(
        "\nSelf-check on the validation episodes (behaviour policy fitted to the logged actions, γ = 0.99; energy score in units of each dimension's spread of s' − s):\n\n| estimator | H | episodes (windows) | model value [95%] | logged return [95%] | difference [95%] | relative | energy score (ignoring s, a) | termination Brier · AUC |\n|---|---|---|---|---|---|---|---|---|\n",
    );
    let num = |v: &serde_json::Value, path: &str| v.pointer(path).and_then(serde_json::Value::as_f64);
    let interval = |v: &serde_json::Value, side: &str| {
        format!(
            "{} [{}, {}]",
            opt(num(v, &format!("/{side}/mean")), 2),
            opt(num(v, &format!("/{side}/low")), 2),
            opt(num(v, &format!("/{side}/high")), 2)
        )
    };
    for (name, check) in checks {
        let scores = format!(
            "{} ({})",
            opt(num(check, "/transitions/energy_score"), 3),
            opt(num(check, "/transitions/marginal_energy_score"), 3)
        );
        let termination =
            format!("{} · {}", opt(num(check, "/termination/brier"), 5), opt(num(check, "/termination/auc"), 3));
        for b in check.get("behavior_value").and_then(serde_json::Value::as_array).into_iter().flatten() {
            let _ = writeln!(
                out,
                "| {name} | {} | {} | {} | {} | {} | {} | {scores} | {termination} |",
                opt(num(b, "/horizon"), 0),
                match num(b, "/windows").filter(|&w| w > 0.0) {
                    Some(w) => format!("{} ({w})", opt(num(b, "/episodes"), 0)),
                    None => opt(num(b, "/episodes"), 0),
                },
                interval(b, "model"),
                interval(b, "logged"),
                interval(b, "difference"),
                num(b, "/relative_difference").map_or("–".into(), |r| format!("{:+.1}%", 100.0 * r)),
            );
        }
    }
}

fn speed_section(out: &mut String, speeds: &[SpeedResult]) {
    if speeds.is_empty() {
        return;
    }
    out.push_str("## Sampler speed\n\n| task | model | rollouts × H | evaluation s | mean rollout length | transitions/s | projected s for rollouts × H | target s | machine | command |\n|---|---|---|---|---|---|---|---|---|---|\n");
    for s in speeds {
        let _ = writeln!(
            out,
            "| {} | {} | {} × {} | {:.1} | {:.1} | {:.0} | {:.1} | {:.0} | {} ({} cores{}), {} | `{}` |",
            s.task,
            s.estimator,
            s.rollouts,
            s.horizon,
            s.server_wall_s,
            s.mean_episode_length,
            s.transitions_per_s,
            s.projected_full_s,
            s.target_s,
            s.machine.cpu,
            s.machine.cores,
            load(&s.machine),
            s.threads,
            rerunnable(&s.command)
        );
    }
    out.push('\n');
    for s in speeds {
        let verdict = if s.projected_full_s <= s.target_s { "meets" } else { "misses" };
        // The job's config is {"ensemble_size": K, "hyperparameters": {...}}.
        let hyperparameters = &s.config["hyperparameters"];
        let arch = ["network", "sampler"]
            .iter()
            .filter_map(|k| hyperparameters.get(*k).map(|v| format!("{k} = {v}")))
            .chain(s.sampler_steps.map(|n| format!("evaluated with sampler_steps = {n}")))
            .collect::<Vec<_>>()
            .join(", ");
        let _ = writeln!(
            out,
            "- {} {}: {verdict} the {:.0} s target ({:.1} s projected, {:.1} s measured for rollouts of mean length {:.1}). {} Model: {arch}.",
            s.task, s.estimator, s.target_s, s.projected_full_s, s.server_wall_s, s.mean_episode_length, s.note
        );
    }
    out.push('\n');
}

/// The whole report as Markdown; `report_command` is the command that writes it.
pub fn markdown(runs: &[BenchResults], speeds: &[SpeedResult], report_command: &str) -> String {
    let mut out = String::new();
    out.push_str("# Benchmarks\n\n");
    out.push_str(
        "Accuracy and cost of the service's estimators on logged datasets, measured end to end: each task's MCAP is \
uploaded over gRPC to a service on a fresh database, each model kind is trained through `CreateTrainingJob` / \
`WatchJob`, and every target policy is evaluated with `EvaluatePolicy`. Scores follow `docs/scoring.md`, with `R = max V − min V` over the task's targets: NAE = mean |V̂ − V| / R (and its \
median); clipped AE = Deep OPE's mean |p − g| with p = min((V̂ − min V)/R, 2); Spearman ρ of V̂ and V (average ranks \
for ties); regret@k = 1 − the best normalised true value among the k highest estimates; coverage = share of true \
values inside the 95 % interval; width / R = mean interval width over R. Ground-truth means count as exact.\n\n",
    );
    out.push_str(
        "**Naming.** A `dsm` row is the diffusion model without bridge stages (DSM only, `bridge.stages` 0), and so \
is every `cdsb` row in quick mode, which sets no stages; only a full-mode `cdsb` row is the full CDSB method. A \
`-residual` suffix diffuses the standardised residual `s' − s`, `-linear` what a linear-Gaussian least-squares \
reference of it misses, `-gaussref` the residual whitened by a Gaussian dynamics model trained first \
(`crates/bridge/README.md`, \"Reference\"); `KIND-ensembleK` is a bootstrap ensemble of K \
members, and a row without that suffix is one model (the service trains CDSB as an ensemble of 5 unless told \
otherwise since December 25; the bench asks for `ensemble_size` 1 there). A `-10k` suffix marks a full-mode run made when the diffusion models' default was 10 000 DSM steps \
(quick mode trains 800), or run with 10 000 DSM steps; full-mode `cdsb` and `dsm` rows without a step suffix \
were trained at 30 000, the default from then until December 25, and a `-60k` suffix marks a run with 60 000 \
(`--cdsb-dsm-steps 60000`, the default since: `crates/bridge/README.md`, \"Training length\"), whose rows were \
named `cdsb`, renamed so in their `results.json`; the runs in folders named `-bounded` sampled with the bounded \
denoiser (`crates/bridge/README.md`, \"Bounded denoising\"), which every model trained since does. A `-short` suffix marks the short \
reference: VE σ from 0.01 to 1 in the Gaussian reference's whitened units (`--cdsb-sigma-max 1`), its `cdsb` rows \
with 6 bridge stages at learning rate 1e-4 (`crates/bridge/README.md`, \"The bridge on a short reference\"); \
those runs named their rows `dsm-gaussref` and `cdsb-gaussref`, renamed so in their `results.json`. \
A `-per-row-time` suffix marks a full-mode DSM run at the 30 000-step default made when every training row drew \
its own diffusion time (since December 24 runs of 8 rows share one, stratified over the time range: \
`docs/bridge-method.md`, \"Stage 0 denoising score matching\"); those runs named their rows `dsm`, renamed so in \
their `results.json`. Every run before then drew one time per row. A `-w192` suffix marks a residual MLP 192 \
wide instead of the default 256 (`--cdsb-hidden-size 192`); that run named its rows `cdsb`, renamed so in its \
`results.json`. A `-layer-norm` suffix marks FQE, and the DR built on its Q-functions, with layer normalisation in \
the Q-network (`--fqe-layer-norm true`, `crates/fqe/README.md`); that run named its rows `fqe` and `dr`, renamed \
so in its `results.json`. A `-tue50` suffix marks FQE (and its DR) with a target-network copy every 50 steps \
instead of 100 (`--fqe-target-update-every 50`, `crates/fqe/README.md`), renamed so in its `results.json`. A \
`-val0.2` suffix marks a model trained with a fifth of the episodes held out for validation and the behaviour \
check instead of a tenth (`--validation-fraction 0.2`, `docs/scoring.md`, \"Intervals\"); those runs named their \
rows `cdsb`, renamed so in their `results.json`. A `-120k` suffix marks 120 000 DSM steps \
(`--cdsb-dsm-steps 120000`, `crates/bridge/README.md`, \"Training length\"), renamed so in its `results.json`. \
`+model-error-oob` marks an ensemble's interval whose behaviour check compared each member on its out-of-bag \
episodes too (`docs/scoring.md`, \"Intervals\"; the service's rule for ensembles since December 25, whose earlier \
`+model-error` rows compared on the validation split alone); those runs named their rows `cdsb-ensemble5` and \
`cdsb-ensemble5+model-error`, renamed `cdsb-60k-ensemble5` (60 000 DSM steps) and so in their `results.json`. A \
`+model-error` suffix marks the interval with the behaviour check (`include_model_error`, `--model-error-interval`), \
the bias-aware interval at the check's bound, which is the service's default interval for a model-based estimate \
since December 24; the unsuffixed model-based rows ask for the Monte Carlo interval alone (`include_model_error` \
false). `+model-error-widened` marks the rule before it, the plain \
interval widened by the bound on each side, in `full-cdsb-model-error-seed0`, `full-cdsb-ensemble5-seed0` and \
`full-cdsb-ensemble5-Pendulum-v1-seed0`, whose rows were named `+model-error` and are renamed so in their \
`results.json` (`docs/scoring.md`, \"Intervals\", works the bias-aware one out for them). `+model-error-tiled` marks \
the check on windows tiling the validation episodes (one every H steps), its rule until December 25, in the \
HalfCheetah and Hopper rows made before then (renamed so in their `results.json`); since then it starts at each \
validation episode's first state, where the evaluations start. Pendulum's episodes are H = 200 steps long, so both \
rules place the same windows there and its rows keep the name.\n\n",
    );
    let _ =
        writeln!(out, "This file was written by `{report_command}` from the runs' `results.json`. To regenerate it:\n");
    // The commands that made the runs, then this report's own.
    out.push_str("```sh\ncargo build --release -p ope-bench\n");
    for command in runs.iter().map(|r| &r.command).chain(speeds.iter().map(|s| &s.command)) {
        let _ = writeln!(out, "{}", rerunnable(command));
    }
    let _ = writeln!(out, "{report_command}\n```\n");

    out.push_str(
        "The data is not part of the repository: the development data folder holds datasets logged from gymnasium \
simulators (`docs/data-format.md` gives their origin and format). `bench-ope generate --env pendulum|linear-gaussian|bimodal --out DIR` writes more tasks \
in the same format from the reference environments of `crates/envs` (Monte Carlo ground truth, or the closed form for \
the linear-Gaussian system); CI runs the quick pipeline on such a task (`crates/bench/tests/smoke.rs`).\n\n",
    );
    seeds_section(&mut out, runs);
    for (run, plots) in runs.iter().zip(plot_names(runs)) {
        run_section(&mut out, run, &plots);
    }
    speed_section(&mut out, speeds);
    out
}

/// Writes the report to `out` and one plot per task and run into `benchmarks/` beside it.
pub fn write_report(
    runs: &[BenchResults],
    speeds: &[SpeedResult],
    report_command: &str,
    out: &Path,
) -> Result<(), BenchError> {
    let dir = out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new(".")).join("benchmarks");
    std::fs::create_dir_all(&dir).map_err(BenchError::io(&dir))?;
    for (run, plots) in runs.iter().zip(plot_names(runs)) {
        for (t, plot) in run.tasks.iter().zip(plots) {
            let title =
                format!("{} ({} mode): estimates and 95% intervals against the true value", t.task, run.mode.as_str());
            plot_task(t, &title, &dir.join(plot))?;
        }
    }
    std::fs::write(out, markdown(runs, speeds, report_command)).map_err(BenchError::io(out))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn runs_that_would_share_a_plot_get_their_own_and_the_first_keeps_the_plain_name() {
        let run: BenchResults = serde_json::from_str(include_str!("../../../benchmarks/quick/results.json")).unwrap();
        let mut reseeded = run.clone();
        reseeded.seed = 7;
        let runs = [run.clone(), run.clone(), reseeded];
        let names = plot_names(&runs);
        let task = &run.tasks[0].task;
        let first = &names[0][0];
        assert_eq!(first, &format!("{}.svg", plot_name(task, &run)));
        assert_eq!(names[1][0], format!("{}-2.svg", plot_name(task, &run)));
        assert!(names[2][0].ends_with("-seed7.svg"), "{}", names[2][0]);
        let all: Vec<&String> = names.iter().flatten().collect();
        let distinct: std::collections::HashSet<&&String> = all.iter().collect();
        assert_eq!(distinct.len(), all.len(), "{all:?}");
        let report = markdown(&runs, &[], "bench-ope report");
        for name in all {
            assert!(report.contains(&format!("(benchmarks/{name})")), "{name} is not referenced");
        }
    }

    #[test]
    fn the_speed_section_names_the_network_and_the_sampler_it_timed() {
        let speed = SpeedResult {
            command: "bench-ope speed".into(),
            machine: crate::Machine { cpu: "cpu".into(), cores: 2, memory_gib: None, load_average: None },
            date: "2026-12-23".into(),
            threads: String::new(),
            task: "Hopper-v5".into(),
            estimator: "cdsb@8".into(),
            config: serde_json::json!({"ensemble_size": 1, "hyperparameters": {
                "network": {"hidden": 256, "blocks": 3},
                "sampler": {"solver": "dpm_solver_2m_sde", "steps": 15}}}),
            note: "note.".into(),
            training_wall_s: 1.0,
            sampler_steps: Some(8),
            policy: "p".into(),
            rollouts: 1000,
            horizon: 200,
            server_wall_s: 9.0,
            wall_s: 9.5,
            mean_episode_length: 180.0,
            transitions_per_s: 20_000.0,
            projected_full_s: 10.0,
            target_s: 10.0,
        };
        let mut out = String::new();
        speed_section(&mut out, &[speed]);
        assert!(out.contains("| Hopper-v5 | cdsb@8 | 1000 × 200 | 9.0 |"), "{out}");
        assert!(out.contains("meets the 10 s target"), "{out}");
        assert!(
            out.contains(r#"network = {"blocks":3,"hidden":256}, sampler = {"solver":"dpm_solver_2m_sde","steps":15}, evaluated with sampler_steps = 8"#),
            "{out}"
        );
    }
}
