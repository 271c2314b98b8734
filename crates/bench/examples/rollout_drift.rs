//! Where model rollouts leave the logged data: rolls each target policy of a task through a
//! stored model and prints, every few steps, the mean model reward, the share of rollouts still
//! running, and the share whose state lies outside the logged states' 0.5–99.5% range in some
//! coordinate (with the coordinate that leaves it most often).
//!
//! ```sh
//! cargo run --release -p ope-bench --example rollout_drift -- TASK_DIR KIND CONFIG.json WEIGHTS [ROLLOUTS [H]]
//! ```
//!
//! `CONFIG.json` and `WEIGHTS` are a stored model's `config_json` and weights blob (the
//! `models` and `model_weights` tables of the service's database); `KIND` is `gaussian` or
//! `cdsb`. Rollouts start from the logged episodes' first states, as evaluations do.

mod stored;

use ope_core::Policy;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

fn main() -> Result<(), stored::Error> {
    let args: Vec<String> = std::env::args().collect();
    let [_, task_dir, kind, config, weights, rest @ ..] = args.as_slice() else {
        return Err("usage: rollout_drift TASK_DIR KIND CONFIG.json WEIGHTS [ROLLOUTS [H]]".into());
    };
    let rollouts: usize = rest.first().map(|r| r.parse()).transpose()?.unwrap_or(200);
    let horizon: usize = rest.get(1).map(|r| r.parse()).transpose()?.unwrap_or(200);
    let (task, data) = stored::task_and_data(task_dir)?;
    let od = data.observation_dim;
    let members = stored::transition_members(kind, config, weights)?;
    let model = &members[0];

    // The logged states' 0.5% and 99.5% quantiles per coordinate.
    let rows = data.observations.len() / od;
    let (low, high): (Vec<f32>, Vec<f32>) = (0..od)
        .map(|j| {
            let mut col: Vec<f32> = (0..rows).map(|i| data.observations[i * od + j]).collect();
            col.sort_by(f32::total_cmp);
            (col[rows / 200], col[rows - 1 - rows / 200])
        })
        .unzip();

    for target in &task.targets {
        let mut policy = target.policy.clone();
        let mut rng = StdRng::seed_from_u64(0);
        let mut obs = stored::episode_starts(&data, rollouts, &mut rng);
        let mut alive = vec![true; rollouts];
        let mut total = vec![0.0f64; rollouts];
        println!("## {} ({kind})", target.name);
        println!("| step | alive | mean reward (alive) | outside the data's range | most often outside |");
        println!("|---|---|---|---|---|");
        for t in 0..horizon {
            let actions = policy.act(&obs, &mut rng)?;
            let out = model.step(&obs, &actions, &mut rng)?;
            let (mut reward_sum, mut running, mut outside) = (0.0f64, 0usize, 0usize);
            let mut per_coordinate = vec![0usize; od];
            for k in 0..rollouts {
                if !alive[k] {
                    continue;
                }
                running += 1;
                reward_sum += out.rewards[k] as f64;
                total[k] += out.rewards[k] as f64;
                let next = &out.next_observations[k * od..(k + 1) * od];
                let mut any = false;
                for j in 0..od {
                    if next[j] < low[j] || next[j] > high[j] {
                        per_coordinate[j] += 1;
                        any = true;
                    }
                }
                outside += any as usize;
                if rng.random::<f32>() < out.terminal_probs[k] {
                    alive[k] = false;
                }
            }
            obs = out.next_observations;
            if t % 20 == 0 || t + 1 == horizon {
                let (worst, count) = per_coordinate.iter().enumerate().max_by_key(|(_, c)| **c).unwrap();
                println!(
                    "| {t} | {running} | {:.3} | {:.2} | obs[{worst}] ({:.2}) |",
                    reward_sum / running.max(1) as f64,
                    outside as f64 / running.max(1) as f64,
                    *count as f64 / running.max(1) as f64
                );
            }
        }
        println!("mean return {:.1}\n", total.iter().sum::<f64>() / rollouts as f64);
    }
    Ok(())
}
