//! Whether a model's reward head agrees with the states its own dynamics sample: fits a
//! quadratic reward proxy `r ≈ w · φ(s, a, s')` (a constant, `s`, `s'`, their squares and the
//! squared actions) by least squares on the logged transitions, prints its R² there, then rolls
//! each target policy of the task through a stored model and prints, every few steps, the head's
//! mean reward beside the proxy's on the same sampled transitions.
//!
//! Where the proxy explains the logged reward almost exactly (MuJoCo rewards are a velocity plus
//! an action cost), a gap between the two columns on a target's rollouts says that the reward
//! head extrapolates badly off the data; agreement says that a wrong value comes from the
//! dynamics.
//!
//! ```sh
//! cargo run --release -p ope-bench --example reward_consistency -- TASK_DIR KIND CONFIG.json WEIGHTS [ROLLOUTS [H]]
//! ```
//!
//! The arguments are those of the `rollout_drift` example.

mod stored;

use ope_core::Policy;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// `[1, s, s', s², s'², a²]`.
fn features(s: &[f32], a: &[f32], next: &[f32]) -> Vec<f64> {
    let mut phi = Vec::with_capacity(1 + 4 * s.len() + a.len());
    phi.push(1.0);
    phi.extend(s.iter().chain(next).map(|&x| x as f64));
    phi.extend(s.iter().chain(next).map(|&x| (x as f64).powi(2)));
    phi.extend(a.iter().map(|&x| (x as f64).powi(2)));
    phi
}

/// Solves `(XᵀX + λI) w = Xᵀy` by Gaussian elimination with partial pivoting.
fn least_squares(rows: &[Vec<f64>], y: &[f64]) -> Vec<f64> {
    let m = rows[0].len();
    let mut a = vec![0.0; m * (m + 1)];
    for (phi, &target) in rows.iter().zip(y) {
        for i in 0..m {
            for j in 0..m {
                a[i * (m + 1) + j] += phi[i] * phi[j];
            }
            a[i * (m + 1) + m] += phi[i] * target;
        }
    }
    for i in 0..m {
        a[i * (m + 1) + i] += 1e-6 * rows.len() as f64;
    }
    for col in 0..m {
        let pivot =
            (col..m).max_by(|&p, &q| a[p * (m + 1) + col].abs().total_cmp(&a[q * (m + 1) + col].abs())).unwrap();
        for j in 0..=m {
            a.swap(col * (m + 1) + j, pivot * (m + 1) + j);
        }
        for row in 0..m {
            if row != col {
                let factor = a[row * (m + 1) + col] / a[col * (m + 1) + col];
                for j in col..=m {
                    a[row * (m + 1) + j] -= factor * a[col * (m + 1) + j];
                }
            }
        }
    }
    (0..m).map(|i| a[i * (m + 1) + m] / a[i * (m + 1) + i]).collect()
}

fn dot(w: &[f64], phi: &[f64]) -> f64 {
    w.iter().zip(phi).map(|(a, b)| a * b).sum()
}

fn main() -> Result<(), stored::Error> {
    let args: Vec<String> = std::env::args().collect();
    let [_, task_dir, kind, config, weights, rest @ ..] = args.as_slice() else {
        return Err("usage: reward_consistency TASK_DIR KIND CONFIG.json WEIGHTS [ROLLOUTS [H]]".into());
    };
    let rollouts: usize = rest.first().map(|r| r.parse()).transpose()?.unwrap_or(200);
    let horizon: usize = rest.get(1).map(|r| r.parse()).transpose()?.unwrap_or(200);
    let (task, data) = stored::task_and_data(task_dir)?;
    let (od, ad) = (data.observation_dim, data.action_dim);
    let members = stored::transition_members(kind, config, weights)?;
    let model = &members[0];

    let steps = data.rewards.len();
    let phis: Vec<Vec<f64>> = (0..steps)
        .map(|i| {
            features(
                &data.observations[i * od..(i + 1) * od],
                &data.actions[i * ad..(i + 1) * ad],
                &data.next_observations[i * od..(i + 1) * od],
            )
        })
        .collect();
    let y: Vec<f64> = data.rewards.iter().map(|&r| r as f64).collect();
    let w = least_squares(&phis, &y);
    let mean = y.iter().sum::<f64>() / steps as f64;
    let total: f64 = y.iter().map(|r| (r - mean).powi(2)).sum();
    let residual: f64 = phis.iter().zip(&y).map(|(phi, r)| (r - dot(&w, phi)).powi(2)).sum();
    println!("reward proxy on the logged transitions: R² {:.5}\n", 1.0 - residual / total);

    for target in &task.targets {
        let mut policy = target.policy.clone();
        let mut rng = StdRng::seed_from_u64(0);
        let mut obs = stored::episode_starts(&data, rollouts, &mut rng);
        let mut alive = vec![true; rollouts];
        let (mut head_return, mut proxy_return) = (0.0f64, 0.0f64);
        let (mut head_window, mut proxy_window, mut window_steps) = (0.0f64, 0.0f64, 0usize);
        println!("## {} ({kind})", target.name);
        println!("| steps | alive at the end | head reward | proxy reward |");
        println!("|---|---|---|---|");
        let mut window_start = 0;
        for t in 0..horizon {
            let actions = policy.act(&obs, &mut rng)?;
            let out = model.step(&obs, &actions, &mut rng)?;
            for k in 0..rollouts {
                if !alive[k] {
                    continue;
                }
                let phi = features(
                    &obs[k * od..(k + 1) * od],
                    &actions[k * ad..(k + 1) * ad],
                    &out.next_observations[k * od..(k + 1) * od],
                );
                let (head, proxy) = (out.rewards[k] as f64, dot(&w, &phi));
                head_window += head;
                proxy_window += proxy;
                head_return += head;
                proxy_return += proxy;
                window_steps += 1;
                if rng.random::<f32>() < out.terminal_probs[k] {
                    alive[k] = false;
                }
            }
            obs = out.next_observations;
            if (t + 1) % 20 == 0 || t + 1 == horizon {
                let n = window_steps.max(1) as f64;
                let running = alive.iter().filter(|&&a| a).count();
                println!("| {window_start}–{t} | {running} | {:.3} | {:.3} |", head_window / n, proxy_window / n);
                (head_window, proxy_window, window_steps, window_start) = (0.0, 0.0, 0, t + 1);
            }
        }
        println!(
            "mean return: head {:.1}, proxy {:.1}\n",
            head_return / rollouts as f64,
            proxy_return / rollouts as f64
        );
    }
    Ok(())
}
