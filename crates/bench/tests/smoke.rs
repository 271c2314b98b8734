//! CI smoke test: generate a tiny task with the reference environments, run the quick pipeline
//! against an in-process service, write the report, and check that every number is finite and in
//! range. It checks that the pipeline works, not how accurate the estimators are.

use ope_bench::{
    generate_task, load_task, run_task, write_report, BenchResults, EnvKind, GenerateSettings, Machine, Metrics, Mode,
    Service, SettingResult,
};

fn check_metrics(m: &Metrics, what: &str) {
    let nonneg = [
        m.abs_error_mean,
        m.abs_error_median,
        m.nae_mean,
        m.nae_median,
        m.nae_clipped_mean,
        m.mean_normalised_width,
        m.value_range,
    ];
    assert!(nonneg.iter().all(|x| x.is_finite() && *x >= 0.0), "{what}: {m:?}");
    assert!((0.0..=1.0).contains(&m.coverage), "{what}: coverage {}", m.coverage);
    assert!((0.0..=1.0).contains(&m.regret_at_1) && (0.0..=1.0).contains(&m.regret_at_5), "{what}: {m:?}");
    assert!(m.regret_at_5 <= m.regret_at_1, "{what}: regret@5 above regret@1");
    if let Some(rho) = m.spearman {
        assert!(rho.is_finite() && rho.abs() <= 1.0, "{what}: Spearman {rho}");
    }
}

fn check_setting(s: &SettingResult, targets: usize, what: &str) {
    assert_eq!(s.policies.len(), targets, "{what}");
    for p in &s.policies {
        let numbers =
            [p.truth, p.estimate, p.standard_error, p.ci_low, p.ci_high, p.mean_episode_length, p.server_wall_s];
        assert!(numbers.iter().all(|x| x.is_finite()), "{what}: {p:?}");
        assert!(p.ci_low <= p.estimate && p.estimate <= p.ci_high, "{what}: {p:?}");
        assert!(p.standard_error >= 0.0 && (0.0..=1.0).contains(&p.termination_rate), "{what}: {p:?}");
    }
    let c = &s.evaluation;
    assert!(c.transitions > 0.0 && c.transitions_per_s > 0.0 && c.wall_s > 0.0, "{what}: {c:?}");
    check_metrics(&s.metrics, what);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn quick_pipeline_on_a_generated_task() {
    let dir = tempfile::tempdir().unwrap();
    let task_dir = dir.path().join("data").join("pendulum-smoke");
    let settings = GenerateSettings { env: EnvKind::Pendulum, episodes: 20, truth_episodes: 100, seed: 3 };
    generate_task(&task_dir, &settings).unwrap();
    let task = load_task(&task_dir).unwrap();

    // The quick mode, made tinier still for a debug build.
    let mut run = Mode::Quick.settings(vec!["gaussian".into(), "cdsb".into(), "pdwis".into()]);
    run.gaussian.steps = Some(300);
    run.cdsb.dsm_steps = Some(150);
    run.cdsb.head_steps = Some(150);
    run.cdsb.hidden_size = Some(32);
    run.cdsb.sampling_steps = Some(8);
    run.rollouts = 40;
    run.secondary = true;
    // The diffusion model once more at 4 sampler steps: a row of its own, `cdsb@4`.
    run.sampler_steps = vec![4];

    let service = Service::start_in_process(None).await.unwrap();
    let result = run_task(&service, &task, &run, &mut |line| eprintln!("{line}")).await.unwrap();
    service.shutdown().await.unwrap();

    assert_eq!(result.dataset.episodes, 20);
    assert_eq!(result.dataset.steps, 20 * 200);
    let names: Vec<&str> = result.estimators.iter().map(|e| e.estimator.as_str()).collect();
    assert_eq!(names, ["gaussian", "cdsb", "cdsb@4", "pdwis"]);
    assert_eq!(result.estimators[2].model_id, result.estimators[1].model_id, "the same model at 4 steps");
    for e in &result.estimators {
        match &e.training {
            Some(t) => assert!(
                t.wall_s > 0.0 && t.examples > 0.0 && t.examples_per_s.is_finite() && t.examples_per_s > 0.0,
                "{}: {t:?}",
                e.estimator
            ),
            None if e.estimator == "cdsb@4" => {}
            None => {
                assert_eq!(
                    (e.estimator.as_str(), e.model_id),
                    ("pdwis", None),
                    "only importance sampling and re-evaluations train nothing"
                );
                assert!(e.primary.policies.iter().all(|p| p.importance.as_ref().is_some_and(|w| w.weights > 0)));
            }
        }
        assert!(e.peak_memory_mib.is_some_and(|m| m > 0.0));
        check_setting(&e.primary, task.targets.len(), &format!("{} primary", e.estimator));
        assert_eq!((e.primary.horizon, e.primary.gamma), (200, 1.0));
        let secondary = e.secondary.as_ref().expect("the secondary setting was requested");
        check_setting(secondary, task.targets.len(), &format!("{} secondary", e.estimator));
        assert_eq!((secondary.horizon, secondary.gamma, secondary.unit.as_str()), (200, 0.99, "per-step"));
    }

    // The report and its plot, from results that went through JSON.
    let results = BenchResults {
        command: "smoke".into(),
        mode: Mode::Quick,
        machine: Machine::detect(),
        date: ope_bench::today_utc(),
        server: "in-process".into(),
        threads: ope_bench::thread_settings(),
        seed: 0,
        tasks: vec![result],
        wall_s: 1.0,
    };
    let json = serde_json::to_string(&results).unwrap();
    let back: BenchResults = serde_json::from_str(&json).unwrap();
    let report = dir.path().join("BENCHMARKS.md");
    write_report(std::slice::from_ref(&back), &[], "smoke", &report).unwrap();
    let text = std::fs::read_to_string(&report).unwrap();
    assert!(
        text.contains("pendulum-smoke")
            && text.contains("benchmarks/pendulum-smoke-quick-gaussian_cdsb_cdsb@4_pdwis.svg"),
        "{text}"
    );
    // Both model kinds trained with validation episodes, so both report a self-check.
    for kind in ["gaussian", "cdsb"] {
        assert!(
            text.lines().any(|l| l.starts_with(&format!("| {kind} | 200 | "))),
            "no self-check row at H = 200 for {kind}: {text}"
        );
    }
    let svg =
        std::fs::read_to_string(dir.path().join("benchmarks/pendulum-smoke-quick-gaussian_cdsb_cdsb@4_pdwis.svg"))
            .unwrap();
    assert!(svg.starts_with("<svg") && svg.contains("gaussian"), "plot");

    // Runs of one mode get a summary over seeds: the same figures twice have a standard deviation
    // of zero, and a later-listed run of a seed already counted (here with a worse NAE) is left
    // out, so a superseded run cannot be counted twice.
    let reseeded = BenchResults { seed: 1, ..back.clone() };
    let mut superseded = back.clone();
    superseded.tasks[0].estimators[0].primary.metrics.nae_mean += 1.0;
    write_report(&[back.clone(), reseeded, superseded], &[], "smoke", &report).unwrap();
    let text = std::fs::read_to_string(&report).unwrap();
    let nae = back.tasks[0].estimators[0].primary.metrics.nae_mean;
    let row = format!("| pendulum-smoke | gaussian (2 seeds) | {nae:.3} ± 0.000 |");
    assert!(text.contains("## quick mode over training seeds 0, 1") && text.contains(&row), "{text}");
    let paper = &back.tasks[0].estimators[0].secondary.as_ref().unwrap().metrics;
    let paper_row = format!(
        "| pendulum-smoke | gaussian (2 seeds) | {:.3} ± 0.000 | {:.3} ± 0.000 |",
        paper.abs_error_median, paper.nae_mean
    );
    assert!(text.contains(&paper_row), "no paper-unit row over seeds: {text}");
    assert!(!text.contains("(reference, one run)"), "quick mode has no PyTorch reference rows");

    // In full mode, the PyTorch references of a shared task stand beside its rows.
    let mut full = BenchResults { mode: Mode::Full, ..back.clone() };
    full.tasks[0].task = "Pendulum-v1".into();
    write_report(&[full.clone(), BenchResults { seed: 1, ..full }], &[], "smoke", &report).unwrap();
    let text = std::fs::read_to_string(&report).unwrap();
    assert!(
        text.contains("| Pendulum-v1 | PyTorch Diff-MB (DSM only) (reference, one run) | 0.068 | 0.97 | | |"),
        "{text}"
    );
}
