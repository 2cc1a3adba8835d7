"""A Transporter-style push policy learned from the scripted expert's pushes (Zeng et al.
2020, Ravens' TransporterAgent, with push start and end in the place of pick and place).

- ``network``: the attention (push start) and transport (push end) heads on the field, goal
  mask and obstacle mask;
- ``labels``: the inputs and labels of expert pushes, and the rotations that augment them;
- ``training``: imitation of the expert (``train_transporter``, ``train.py transporter``);
- ``checkpoint``: the policy's files (``save_policy``, ``load_policy``: None is the shipped
  ``transporter_1k.pt``; ``checkpoint_tag``, ``policy_costs``);
- ``planner``: ``TransporterPlanner``, the best push of its heatmaps that passes the expert's
  constraints, and the proposals that seed the NFD search.
"""

from __future__ import annotations

from .checkpoint import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    checkpoint_tag,
    load_policy,
    policy_costs,
    policy_path,
    save_policy,
    shipped_policy_path,
)
from .labels import (
    augment_angles,
    batch_input,
    dataset_tensors,
    heading_bin,
    net_input,
    push_labels,
    rotate_batch,
    training_batch,
)
from .network import TransporterConfig, TransporterNet, num_parameters
from .planner import WIDENING, TransporterPlanner
from .training import PolicyTrainConfig, losses, train_transporter

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "WIDENING",
    "PolicyTrainConfig",
    "TransporterConfig",
    "TransporterNet",
    "TransporterPlanner",
    "augment_angles",
    "batch_input",
    "checkpoint_tag",
    "dataset_tensors",
    "heading_bin",
    "load_policy",
    "losses",
    "net_input",
    "num_parameters",
    "policy_costs",
    "policy_path",
    "push_labels",
    "rotate_batch",
    "save_policy",
    "shipped_policy_path",
    "train_transporter",
    "training_batch",
]
