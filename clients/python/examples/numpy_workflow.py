"""The whole workflow from NumPy: upload logged transitions, train a model, evaluate a target
policy inline and the same policy as a remote callable (where a PyTorch policy would go).

    python clients/python/examples/numpy_workflow.py localhost:50051 [--npz PATH] [--onnx PATH] [--hdf5 PATH]

With --npz the arrays are also saved there with np.savez_compressed and uploaded as that file,
which must store the same dataset. With --onnx the policy is also evaluated as that ONNX model
(crates/onnx/fixtures/linear_gain.onnx is the export of a torch nn.Linear(1, 1) with weight −0.5).
With --hdf5 that D4RL-layout HDF5 file is uploaded too (crates/ingest/fixtures/d4rl_small.hdf5).

The data: a one-dimensional linear system s' = 0.9 s + 0.5 a + 0.05 ε, reward −s² − 0.1 a², logged
by a noisy behaviour policy a = −0.3 s + 0.3 ε over 40 episodes of 50 steps.
"""

import sys

import numpy as np

from bridge_ope import Client, mlp_policy, onnx_policy


def logged_data(episodes: int = 40, length: int = 50, seed: int = 0):
    rng = np.random.default_rng(seed)
    obs, act, rew, nxt, timeouts = [], [], [], [], []
    for _ in range(episodes):
        s = rng.uniform(-1.0, 1.0)
        for t in range(length):
            a = -0.3 * s + 0.3 * rng.standard_normal()
            s_next = 0.9 * s + 0.5 * a + 0.05 * rng.standard_normal()
            obs.append([s]), act.append([a]), rew.append(-(s * s) - 0.1 * a * a), nxt.append([s_next])
            timeouts.append(t == length - 1)
            s = s_next
    n = len(obs)
    return dict(
        observations=np.array(obs, np.float32),
        actions=np.array(act, np.float32),
        rewards=np.array(rew, np.float32),
        next_observations=np.array(nxt, np.float32),
        terminals=np.zeros(n, bool),
        timeouts=np.array(timeouts, bool),
    )


def true_value(gain: float, horizon: int, episodes: int = 100_000, seed: int = 1) -> float:
    """The policy's value in the real system, by simulation (start states as logged)."""
    rng = np.random.default_rng(seed)
    s, total = rng.uniform(-1.0, 1.0, episodes), np.zeros(episodes)
    for _ in range(horizon):
        a = gain * s
        total += -(s * s) - 0.1 * a * a
        s = 0.9 * s + 0.5 * a + 0.05 * rng.standard_normal(episodes)
    return float(total.mean())


def main(target: str, npz_path=None, onnx_path=None, hdf5_path=None) -> None:
    arrays = logged_data()
    with Client(target) as client:
        dataset = client.upload_arrays("linear-system", **arrays)
        print(f"uploaded dataset {dataset.id}: {dataset.statistics.steps} steps, {dataset.statistics.episodes} episodes")
        if npz_path is not None:
            np.savez_compressed(npz_path, **arrays)
            from_file = client.upload_npz("linear-system", npz_path)
            if from_file.statistics != dataset.statistics:
                sys.exit(f"the NPZ upload stored other statistics:\n{from_file.statistics}\nthan\n{dataset.statistics}")
            print(f"uploaded {npz_path} as dataset {from_file.id}: the same statistics")
        if hdf5_path is not None:
            d4rl = client.upload_hdf5("d4rl", hdf5_path)
            print(f"uploaded {hdf5_path} as dataset {d4rl.id}: {d4rl.statistics.steps} steps, {d4rl.statistics.episodes} episodes")
        model = client.train(dataset.id, kind="gaussian", seed=1, hidden_sizes=[32, 32], steps=400)
        print(f"trained model {model.id} ({model.name or 'unnamed'})")

        # The target policy a = −0.5 s, deterministic: one identity layer.
        gain = np.array([[-0.5]])
        inline = client.evaluate(model.id, mlp_policy("gain-0.5", [(gain, np.zeros(1))]), horizon=20, rollouts=200, seed=3)
        print(f"inline: value {inline.value:.4f} ± {inline.standard_error:.4f}")
        # Every evaluation is stored; any client can follow one again by its id.
        stored = client.evaluations()[-1]
        watched = client.watch_evaluation(stored.id)
        if watched.value != inline.value:
            sys.exit(f"evaluation {stored.id} watched again is {watched.value}, not {inline.value}")
        print(f"evaluation {stored.id} watched again: the same value")
        # The same policy as a callable that stays in this process.
        remote = client.evaluate_remote(model.id, lambda o: o @ gain.T.astype(np.float32), horizon=20, rollouts=200, seed=3)
        print(f"remote: value {remote.value:.4f} ± {remote.standard_error:.4f}")
        # Same model, start states, noise and policy: the two agree.
        if abs(inline.value - remote.value) > 1e-6 * max(1.0, abs(inline.value)):
            sys.exit(f"inline {inline.value} and remote {remote.value} differ")
        print(f"inline and remote agree; the true value is {true_value(-0.5, 20):.4f}")
        if onnx_path is not None:
            # The same policy as an ONNX model (a PyTorch export), run inside the service.
            exported = client.evaluate(model.id, onnx_policy("gain-0.5-onnx", onnx_path), horizon=20, rollouts=200, seed=3)
            if abs(exported.value - inline.value) > 1e-5 * max(1.0, abs(inline.value)):
                sys.exit(f"ONNX {exported.value} and inline {inline.value} differ")
            print(f"onnx: value {exported.value:.4f}: the same as inline")


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description="The bridge-ope workflow from NumPy.")
    parser.add_argument("target", nargs="?", default="localhost:50051")
    parser.add_argument("--npz", help="also save the arrays to this NPZ file and upload it")
    parser.add_argument("--onnx", help="also evaluate the policy a = -0.5 s as this ONNX model")
    parser.add_argument("--hdf5", help="also upload this D4RL-layout HDF5 file")
    args = parser.parse_args()
    main(args.target, args.npz, args.onnx, args.hdf5)
