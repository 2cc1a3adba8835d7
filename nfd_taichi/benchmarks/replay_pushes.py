"""Plan recorded closed-loop pushes again with the code of a checkout, in a fresh process.

    python replay_pushes.py ROOT CASES OUT

``ROOT``: a checkout of this repository (its ``nfd_taichi/`` and ``kernels/``), or ``-``
for the installed package. ``CASES``: a pickle from ``benchmarks.loop`` (the checkpoint,
torch threads, and per push the planner, budget, observed field, task, failed-push memory
and seed). ``OUT``: a JSON list, one entry a push: seconds and predicted cost.

The script reads only what every revision of the package has (``load_model``,
``config_for_model``, ``Task.from_info``, ``plan_push``), so one driver times the current
code and an older revision alike. Nothing from the package is imported before ``ROOT`` is
put first on the path.
"""

from __future__ import annotations

import json
import pickle
import sys
import time


def _use_checkout(root: str) -> None:
    sys.path.insert(0, root)
    import nfd_taichi

    if not nfd_taichi.__file__.startswith(root):
        raise SystemExit(f"nfd_taichi imported from {nfd_taichi.__file__}, not from {root}")
    nfd_taichi.__path__.append(root)  # nfd_taichi.kernels is ROOT/kernels in a checkout
    import nfd_taichi.kernels

    if not nfd_taichi.kernels.__file__.startswith(root):
        raise SystemExit(f"nfd_taichi.kernels imported from {nfd_taichi.kernels.__file__}")


def main(root: str, cases_path: str, out_path: str) -> None:
    if root != "-":
        _use_checkout(root)
    import torch

    from nfd_taichi.allocator import keep_freed_memory
    from nfd_taichi.grid import Grid
    from nfd_taichi.models import load_model
    from nfd_taichi.planning import Task, config_for_model, plan_push

    keep_freed_memory()
    with open(cases_path, "rb") as f:
        spec = pickle.load(f)
    torch.set_num_threads(spec["threads"])
    model = load_model(spec["checkpoint"])
    for p in model.parameters():
        p.requires_grad_(False)
    out = []
    for case in spec["cases"]:
        grid = Grid.from_dict(case["grid"])
        info = {"goals": case["goals"], "obstacle_mask": case["obstacle_mask"]}
        task = Task.from_info(case["task"], info, grid)
        cfg = config_for_model(model, planner=case["planner"], **case["budget"])
        t0 = time.perf_counter()
        plan = plan_push(model, case["field"], task, cfg, seed=case["seed"], avoid=case["avoid"])
        out.append({"seconds": time.perf_counter() - t0, "predicted_cost": plan.predicted_cost})
    with open(out_path, "w") as f:
        json.dump(out, f)


if __name__ == "__main__":
    if len(sys.argv) != 4:
        raise SystemExit(__doc__)
    main(*sys.argv[1:])
