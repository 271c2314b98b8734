"""Python client of the bridge-ope off-policy evaluation service.

Datasets go in as NumPy arrays in the D4RL/Minari layout, models are trained as jobs, and target
policies are evaluated inline (an MLP given by its weights, or an ONNX model) or remotely (any callable from a
batch of observations to a batch of actions, e.g. a PyTorch module). See clients/python/README.md.
"""

from .client import Client, JobFailed, mlp_policy, onnx_policy

__all__ = ["Client", "JobFailed", "mlp_policy", "onnx_policy"]
