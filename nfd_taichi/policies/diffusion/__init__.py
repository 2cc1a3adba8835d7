"""A Diffusion Policy for pushes learned from the scripted expert's pushes (Chi et al.
2023): a denoiser over the push's Bezier control points, conditioned on an encoding of the
field, goal mask and obstacle mask, trained by DDPM and sampled by DDIM (``diffusers``).

- ``network``: the scene encoder and the FiLM-modulated noise predictor;
- ``labels``: the expert routes as Bezier control points, and the rotations that augment them;
- ``training``: the noise schedule, sampling and imitation (``train_diffusion``,
  ``train.py diffusion``);
- ``checkpoint``: the policy's files (``save_policy``, ``load_policy``: None is the shipped
  ``diffusion_1k.pt``);
- ``planner``: ``DiffusionPlanner``, the first of its sampled pushes that passes the checks,
  and the draws that seed the NFD search.
"""

from __future__ import annotations

from .checkpoint import CHECKPOINT_FORMAT, SHIPPED_POLICY, load_policy, policy_path, save_policy
from .labels import dataset_tensors, from_action, route_controls, to_action, training_batch
from .network import DiffusionConfig, DiffusionNet, num_parameters
from .planner import DiffusionPlanner
from .training import DiffusionTrainConfig, sample_actions, sample_errors, train_diffusion

__all__ = [
    "CHECKPOINT_FORMAT",
    "SHIPPED_POLICY",
    "DiffusionConfig",
    "DiffusionNet",
    "DiffusionPlanner",
    "DiffusionTrainConfig",
    "dataset_tensors",
    "from_action",
    "load_policy",
    "num_parameters",
    "policy_path",
    "route_controls",
    "sample_actions",
    "sample_errors",
    "save_policy",
    "to_action",
    "train_diffusion",
    "training_batch",
]
