//! The behaviour check of a stored bootstrap ensemble two ways: on the validation split alone (as
//! for a single model) and on each member's out-of-bag episodes beside it (what
//! `include_model_error` does for an ensemble), with the same rollout seed, so that the two bias
//! bounds can be set side by side on one trained ensemble.
//!
//! ```sh
//! cargo run --release -p ope-bench --example ensemble_check -- TASK_DIR KIND CONFIG.json WEIGHTS METRICS.json [H [ROLLOUTS [SEED]]]
//! ```
//!
//! `CONFIG.json`, `WEIGHTS` and `METRICS.json` are a stored model's `config_json`, weights blob
//! and `metrics_json` (the `models` and `model_weights` tables of the service's database); the
//! check starts at the episodes' first states, at γ = 1, as an evaluation from the dataset's
//! episode starts does.

mod stored;

use ope_core::{ControlFlow, TransitionModel};
use ope_estimators::{
    behavior_value_check, fit_behavior_policy, BehaviorCheckConfig, BehaviorValueCheck, CheckWindows, CheckedEpisodes,
};

fn ids(value: &serde_json::Value) -> Vec<String> {
    value.as_array().into_iter().flatten().filter_map(|v| v.as_str().map(str::to_owned)).collect()
}

fn print(label: &str, check: &BehaviorValueCheck) {
    let d = &check.difference;
    println!(
        "{label}: {} episodes, logged {:.1}, model − logged {:+.1} [{:+.1}, {:+.1}] (se {:.1}), bias bound {:.1}",
        check.episodes,
        check.logged.mean,
        d.mean,
        d.low,
        d.high,
        d.standard_error,
        d.low.abs().max(d.high.abs())
    );
}

fn main() -> Result<(), stored::Error> {
    let args: Vec<String> = std::env::args().collect();
    let [_, task_dir, kind, config, weights, metrics, rest @ ..] = args.as_slice() else {
        return Err("usage: ensemble_check TASK_DIR KIND CONFIG.json WEIGHTS METRICS.json [H [ROLLOUTS [SEED]]]".into());
    };
    let horizon: u32 = rest.first().map(|r| r.parse()).transpose()?.unwrap_or(200);
    let rollouts: u64 = rest.get(1).map(|r| r.parse()).transpose()?.unwrap_or(1000);
    let seed: u64 = rest.get(2).map(|r| r.parse()).transpose()?.unwrap_or(0);
    let (_, data) = stored::task_and_data(task_dir)?;
    let members = stored::transition_members(kind, config, weights)?;
    let metrics: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(metrics)?)?;
    let index = |id: &String| data.episode_ids.iter().position(|e| e == id);
    let held_out: Vec<usize> = ids(&metrics["validation_episodes"]).iter().filter_map(index).collect();
    let per_member: Vec<Vec<usize>> = metrics["out_of_bag_episodes"]
        .as_array()
        .ok_or("the metrics record no out_of_bag_episodes: not an ensemble trained since they were recorded")?
        .iter()
        .map(|left_out| held_out.iter().copied().chain(ids(left_out).iter().filter_map(index)).collect())
        .collect();
    let refs: Vec<&dyn TransitionModel> = members.iter().map(|m| m.as_ref() as &dyn TransitionModel).collect();
    let behavior = fit_behavior_policy(&data)?.policy;
    let check_config = BehaviorCheckConfig {
        horizon,
        gamma: 1.0,
        rollouts,
        seed,
        confidence_level: 0.95,
        windows: CheckWindows::EpisodeStarts,
    };
    for (label, episodes) in [
        ("validation split", CheckedEpisodes::Shared(&held_out)),
        ("with out-of-bag episodes", CheckedEpisodes::PerMember(&per_member)),
    ] {
        let check =
            behavior_value_check(&refs, &data, episodes, &behavior, &check_config, &mut |_| ControlFlow::Continue)?
                .ok_or("fewer than 2 episodes to compare")?;
        print(label, &check);
    }
    Ok(())
}
