"""A thin layer over the generated `ope.v1` stubs (run clients/python/generate.py first)."""

from __future__ import annotations

import queue
from typing import Callable, Iterable, List, Optional, Sequence

import grpc
import numpy as np

from ope.v1 import dataset_pb2, evaluation_pb2, evaluation_pb2_grpc, step_pb2, training_pb2, training_pb2_grpc
from ope.v1 import dataset_pb2_grpc

# Steps per upload message: well under the service's default 64 MiB message limit for any
# reasonable observation width.
STEPS_PER_MESSAGE = 1024

_ACTIVATIONS = {
    "identity": evaluation_pb2.ACTIVATION_FUNCTION_IDENTITY,
    "relu": evaluation_pb2.ACTIVATION_FUNCTION_RELU,
    "tanh": evaluation_pb2.ACTIVATION_FUNCTION_TANH,
    "sigmoid": evaluation_pb2.ACTIVATION_FUNCTION_SIGMOID,
    "silu": evaluation_pb2.ACTIVATION_FUNCTION_SILU,
    "elu": evaluation_pb2.ACTIVATION_FUNCTION_ELU,
}


class JobFailed(RuntimeError):
    """A training job ended FAILED or CANCELLED; the message is the job's error."""


def mlp_policy(
    name: str,
    layers: Sequence[tuple[np.ndarray, np.ndarray]],
    activation: str = "relu",
    noise_std: Optional[Sequence[float]] = None,
    obs_mean: Optional[Sequence[float]] = None,
    obs_std: Optional[Sequence[float]] = None,
    action_low: Optional[Sequence[float]] = None,
    action_high: Optional[Sequence[float]] = None,
) -> evaluation_pb2.Policy:
    """An inline MLP policy: `layers` are `(weight, bias)` pairs with weights `out × in`, as
    PyTorch's `nn.Linear` stores them (`layer.weight.detach().numpy()`); `activation` follows every
    layer but the last. `noise_std` makes it Gaussian (`a = m + noise_std · ε`, then clipped to
    the bounds when given)."""
    if activation not in _ACTIVATIONS:
        raise ValueError(f"activation {activation!r} is not one of {sorted(_ACTIVATIONS)}")
    messages = []
    for i, (weight, bias) in enumerate(layers):
        weight, bias = np.asarray(weight, dtype=np.float64), np.asarray(bias, dtype=np.float64)
        if weight.ndim != 2 or bias.shape != (weight.shape[0],):
            raise ValueError(f"layer {i}: weight {weight.shape} and bias {bias.shape} are not (out, in) and (out,)")
        last = i == len(layers) - 1
        messages.append(
            evaluation_pb2.DenseLayer(
                weights=weight.ravel().tolist(),
                bias=bias.tolist(),
                activation=_ACTIVATIONS["identity" if last else activation],
            )
        )
    mlp = evaluation_pb2.MlpPolicy(
        layers=messages,
        noise_std=list(noise_std or []),
        obs_mean=list(obs_mean or []),
        obs_std=list(obs_std or []),
        action_low=list(action_low or []),
        action_high=list(action_high or []),
    )
    return evaluation_pb2.Policy(name=name, mlp=mlp)


def onnx_policy(
    name: str,
    model,
    noise_std: Optional[Sequence[float]] = None,
    action_low: Optional[Sequence[float]] = None,
    action_high: Optional[Sequence[float]] = None,
) -> evaluation_pb2.Policy:
    """A policy given as an ONNX model of the action mean, run inside the service: `model` is the
    `.onnx` file's path or bytes, a graph from float32 observations `[N, observation_dim]` to
    action means `[N, action_dim]`, as `torch.onnx.export(net, torch.zeros(1, obs_dim), path,
    input_names=["observations"], dynamic_axes={"observations": {0: "batch"}})` writes it.
    `noise_std` and the bounds act as for `mlp_policy`. Model-based evaluations and policy sets
    take it; importance sampling, FQE and DR need an `mlp_policy`."""
    if not isinstance(model, (bytes, bytearray)):
        with open(model, "rb") as f:
            model = f.read()
    onnx = evaluation_pb2.OnnxPolicy(
        model=bytes(model),
        noise_std=list(noise_std or []),
        action_low=list(action_low or []),
        action_high=list(action_high or []),
    )
    return evaluation_pb2.Policy(name=name, onnx=onnx)


def _column(name: str, values, rows: Optional[int], ndim: int, dtype=np.float32) -> np.ndarray:
    array = np.asarray(values, dtype=dtype)
    if ndim == 2 and array.ndim == 1:
        array = array[:, None]
    if array.ndim != ndim:
        raise ValueError(f"{name} has shape {array.shape}; expected {'(steps, width)' if ndim == 2 else '(steps,)'}")
    if rows is not None and array.shape[0] != rows:
        raise ValueError(f"{name} has {array.shape[0]} rows; observations has {rows}")
    return array


class Client:
    """A connection to one bridge-ope service.

    `target` is `host:port`. With `root_certificates` (PEM bytes of the CA) the channel is TLS;
    with `token` every call sends `authorization: Bearer <token>`."""

    def __init__(self, target: str, token: Optional[str] = None, root_certificates: Optional[bytes] = None):
        if root_certificates is not None:
            self._channel = grpc.secure_channel(target, grpc.ssl_channel_credentials(root_certificates))
        else:
            self._channel = grpc.insecure_channel(target)
        self._metadata = [("authorization", f"Bearer {token}")] if token else []
        self.datasets = dataset_pb2_grpc.DatasetServiceStub(self._channel)
        self.training = training_pb2_grpc.TrainingServiceStub(self._channel)
        self.evaluation = evaluation_pb2_grpc.EvaluationServiceStub(self._channel)

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def upload_arrays(
        self,
        name: str,
        observations,
        actions,
        rewards,
        next_observations,
        terminals,
        timeouts=None,
        behavior_log_probs=None,
        description: str = "",
        request_id: str = "",
    ) -> dataset_pb2.Dataset:
        """Uploads a dataset in the D4RL/Minari array layout: row i is one transition, and an
        episode ends where `terminals` (the MDP ended) or `timeouts` (a time limit cut it) is
        set, or at the last row. Returns the stored dataset with its statistics."""
        obs = _column("observations", observations, None, 2)
        rows = obs.shape[0]
        act = _column("actions", actions, rows, 2)
        rew = _column("rewards", rewards, rows, 1)
        nxt = _column("next_observations", next_observations, rows, 2)
        if nxt.shape[1] != obs.shape[1]:
            raise ValueError(f"next_observations are {nxt.shape[1]} wide; observations {obs.shape[1]}")
        done = _column("terminals", terminals, rows, 1, dtype=bool)
        cut = np.zeros(rows, dtype=bool) if timeouts is None else _column("timeouts", timeouts, rows, 1, dtype=bool)
        logp = None if behavior_log_probs is None else _column("behavior_log_probs", behavior_log_probs, rows, 1, np.float64)
        if rows == 0:
            raise ValueError("the arrays hold no transitions")

        def steps() -> Iterable[step_pb2.Step]:
            episode, t = 0, 0
            for i in range(rows):
                ends = done[i] or cut[i] or i == rows - 1
                step = step_pb2.Step(
                    episode_id=str(episode),
                    t=t,
                    observation=obs[i].tolist(),
                    action=act[i].tolist(),
                    reward=float(rew[i]),
                    next_observation=nxt[i].tolist(),
                    terminal=bool(done[i]),
                    truncated=bool(ends and not done[i]),
                )
                if logp is not None:
                    step.behavior_log_prob = float(logp[i])
                yield step
                episode, t = (episode + 1, 0) if ends else (episode, t + 1)

        def messages() -> Iterable[dataset_pb2.UploadDatasetRequest]:
            header = dataset_pb2.DatasetHeader(
                name=name,
                description=description,
                format=dataset_pb2.DATASET_FORMAT_STEPS,
                request_id=request_id,
                expected_steps=rows,
            )
            yield dataset_pb2.UploadDatasetRequest(header=header)
            batch = []
            for step in steps():
                batch.append(step)
                if len(batch) == STEPS_PER_MESSAGE:
                    yield dataset_pb2.UploadDatasetRequest(steps=dataset_pb2.StepBatch(steps=batch))
                    batch = []
            if batch:
                yield dataset_pb2.UploadDatasetRequest(steps=dataset_pb2.StepBatch(steps=batch))

        return self.datasets.UploadDataset(messages(), metadata=self._metadata)

    def upload_npz(self, name: str, npz, description: str = "", request_id: str = "") -> dataset_pb2.Dataset:
        """Uploads an NPZ file (a path or its bytes) of the D4RL/Minari transition arrays:
        `observations`, `actions`, `rewards`, `next_observations`, `terminals`, optionally
        `timeouts` and `behavior_log_probs` (as `np.savez` or `np.savez_compressed` write them).
        The service reads and checks it as it does any upload."""
        return self._upload_file(name, npz, description, request_id, dataset_pb2.DATASET_FORMAT_NPZ, "npz_chunk")

    def upload_hdf5(self, name: str, hdf5, description: str = "", request_id: str = "") -> dataset_pb2.Dataset:
        """Uploads an HDF5 file (a path or its bytes) of the same arrays as D4RL ships them
        (`infos/action_log_probs` read as the behaviour log-probabilities), without h5py."""
        return self._upload_file(name, hdf5, description, request_id, dataset_pb2.DATASET_FORMAT_HDF5, "hdf5_chunk")

    def _upload_file(self, name, file, description, request_id, format, chunk_field) -> dataset_pb2.Dataset:
        if isinstance(file, (bytes, bytearray)):
            data = file
        else:
            with open(file, "rb") as f:
                data = f.read()
        chunk = 1 << 20

        def messages() -> Iterable[dataset_pb2.UploadDatasetRequest]:
            header = dataset_pb2.DatasetHeader(name=name, description=description, format=format, request_id=request_id)
            yield dataset_pb2.UploadDatasetRequest(header=header)
            for start in range(0, len(data), chunk):
                yield dataset_pb2.UploadDatasetRequest(**{chunk_field: bytes(data[start : start + chunk])})

        return self.datasets.UploadDataset(messages(), metadata=self._metadata)

    def train(
        self,
        dataset_id: int,
        kind: str = "gaussian",
        seed: int = 0,
        on_progress: Optional[Callable[[training_pb2.Job], None]] = None,
        ensemble_size: Optional[int] = None,
        **hyperparameters,
    ) -> training_pb2.Model:
        """Queues a training job (`kind` "gaussian", "cdsb" or "fqe"; `hyperparameters` are the
        fields of its `*Hyperparameters` message), follows it to the end and returns the model.
        Raises JobFailed with the job's error if it fails or is cancelled."""
        kinds = {
            "gaussian": (training_pb2.MODEL_KIND_GAUSSIAN, training_pb2.GaussianHyperparameters),
            "cdsb": (training_pb2.MODEL_KIND_CDSB, training_pb2.CdsbHyperparameters),
            "fqe": (training_pb2.MODEL_KIND_FQE, training_pb2.FqeHyperparameters),
        }
        if kind not in kinds:
            raise ValueError(f"kind {kind!r} is not one of {sorted(kinds)}")
        proto_kind, message = kinds[kind]
        request = training_pb2.CreateTrainingJobRequest(dataset_id=dataset_id, kind=proto_kind, seed=seed)
        getattr(request, kind).CopyFrom(message(**hyperparameters))
        if ensemble_size is not None:
            request.ensemble_size = ensemble_size
        job = self.training.CreateTrainingJob(request, metadata=self._metadata)
        for event in self.training.WatchJob(training_pb2.WatchJobRequest(id=job.id), metadata=self._metadata):
            job = event.job
            if on_progress is not None:
                on_progress(job)
            if event.final:
                break
        if job.state != training_pb2.JOB_STATE_SUCCEEDED:
            state = training_pb2.JobState.Name(job.state)
            raise JobFailed(f"job {job.id} ended {state}: {job.error}")
        return self.training.GetModel(training_pb2.GetModelRequest(id=job.model_id), metadata=self._metadata)

    def evaluate(
        self,
        model_id: int,
        policy: evaluation_pb2.Policy,
        horizon: int,
        gamma: float = 1.0,
        rollouts: int = 1000,
        seed: int = 0,
        on_progress: Optional[Callable[[evaluation_pb2.EvaluationProgress], None]] = None,
        **fields,
    ) -> evaluation_pb2.ValueEstimate:
        """Evaluates an inline policy (see `mlp_policy`); `fields` are further
        EvaluatePolicyRequest fields (estimator, start_states, request_id …)."""
        request = evaluation_pb2.EvaluatePolicyRequest(
            model_id=model_id, policy=policy, horizon=horizon, gamma=gamma, rollouts=rollouts, seed=seed, **fields
        )
        return _estimate(self.evaluation.EvaluatePolicy(request, metadata=self._metadata), on_progress)

    def watch_evaluation(
        self,
        evaluation_id: int,
        on_progress: Optional[Callable[[evaluation_pb2.EvaluationProgress], None]] = None,
    ) -> evaluation_pb2.ValueEstimate:
        """Follows a stored evaluation to its estimate: one still running (an `evaluate` that was
        interrupted goes on in the service) or a finished one. A failed or cancelled evaluation
        raises the grpc.RpcError it ended with."""
        request = evaluation_pb2.WatchEvaluationRequest(id=evaluation_id)
        return _estimate(self.evaluation.WatchEvaluation(request, metadata=self._metadata), on_progress)

    def cancel_evaluation(self, evaluation_id: int) -> evaluation_pb2.Evaluation:
        """Stops a running evaluation (within a rollout step)."""
        request = evaluation_pb2.CancelEvaluationRequest(id=evaluation_id)
        return self.evaluation.CancelEvaluation(request, metadata=self._metadata)

    def evaluations(self) -> List[evaluation_pb2.Evaluation]:
        """Every stored evaluation, with its state, in id order."""
        found, token = [], ""
        while True:
            request = evaluation_pb2.ListEvaluationsRequest(page_size=1000, page_token=token)
            page = self.evaluation.ListEvaluations(request, metadata=self._metadata)
            found.extend(page.evaluations)
            token = page.next_page_token
            if not token:
                return found

    def evaluate_remote(
        self,
        model_id: int,
        act: Callable[[np.ndarray], np.ndarray],
        horizon: int,
        gamma: float = 1.0,
        rollouts: int = 1000,
        seed: int = 0,
        **fields,
    ) -> evaluation_pb2.ValueEstimate:
        """Evaluates a policy that stays here: the service sends batches of observations
        (`rows × observation_dim` float32) and `act` answers each with `rows × action_dim`
        actions. Any callable does: a NumPy function, or a PyTorch module wrapped as
        `lambda obs: module(torch.from_numpy(obs)).detach().numpy()`. A stochastic policy draws
        its own noise."""
        request = evaluation_pb2.EvaluatePolicyRequest(
            model_id=model_id, horizon=horizon, gamma=gamma, rollouts=rollouts, seed=seed, **fields
        )
        outbox: "queue.Queue[Optional[evaluation_pb2.RemotePolicyMessage]]" = queue.Queue()
        outbox.put(evaluation_pb2.RemotePolicyMessage(request=request))

        def outgoing():
            while (message := outbox.get()) is not None:
                yield message

        events = self.evaluation.EvaluateRemotePolicy(outgoing(), metadata=self._metadata)
        estimate = None
        try:
            for event in events:
                kind = event.WhichOneof("event")
                if kind == "observations":
                    batch = event.observations
                    obs = np.asarray(batch.observations, dtype=np.float32).reshape(batch.rows, -1)
                    actions = np.asarray(act(obs), dtype=np.float32)
                    if actions.ndim == 1:
                        actions = actions[:, None]
                    if actions.shape[0] != batch.rows:
                        raise ValueError(f"the policy answered {actions.shape[0]} rows for {batch.rows} observations")
                    answer = evaluation_pb2.ActionBatch(batch_id=batch.batch_id, actions=actions.ravel().tolist())
                    outbox.put(evaluation_pb2.RemotePolicyMessage(actions=answer))
                elif kind == "estimate":
                    # The last event: closing our side lets the call complete.
                    estimate = event.estimate
                    outbox.put(None)
        except BaseException:
            events.cancel()
            raise
        finally:
            outbox.put(None)
        if estimate is None:
            raise RuntimeError("the evaluation stream ended without an estimate")
        return estimate


def _estimate(responses, on_progress) -> evaluation_pb2.ValueEstimate:
    """The estimate at the end of an EvaluatePolicy or WatchEvaluation stream."""
    for response in responses:
        if response.WhichOneof("event") == "progress" and on_progress is not None:
            on_progress(response.progress)
        elif response.WhichOneof("event") == "estimate":
            return response.estimate
    raise RuntimeError("the evaluation stream ended without an estimate")
