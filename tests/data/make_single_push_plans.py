"""Record ``single_push_plans.json``: the one-push plans of the shipped model on four env
scenes (gather, gather with an obstacle, split, spread), every planner, cropped and
whole-field rollouts, a tiny budget. ``tests/test_lookahead.py`` checks that the planner
with a horizon of one reproduces them exactly.

    python tests/data/make_single_push_plans.py
"""

import base64
import json
from pathlib import Path

import numpy as np
import torch

from nfd_taichi.models import load_model
from nfd_taichi.planning import Task, Weights, config_for_model, plan_push
from nfd_taichi.scene import sample_scene
from nfd_taichi.sim import EnvConfig, PileEnv

# the paper's objective: spread's side term off
PAPER = Weights(spread_side_weight=0.0)

BUDGET = {"samples": 24, "refine": 12, "iters": 3, "seed": 7}
SCENES = [("gather", False), ("gather", True), ("split", False), ("spread", False)]


def main() -> None:
    torch.set_num_threads(1)
    model = load_model()
    env = PileEnv(EnvConfig())
    scenes, plans = [], []
    for i, (kind, obstacle) in enumerate(SCENES):
        options = sample_scene(kind, np.random.default_rng(100 + i), env.config.grid, obstacle)
        field_, info = env.reset(seed=100 + i, options=options)
        field_ = np.asarray(field_, dtype=np.float32)
        scenes.append(
            {
                "kind": kind,
                "goals": options["goals"],
                "obstacles": options["obstacles"],
                "field_float32_b64": base64.b64encode(field_.tobytes()).decode(),
            }
        )
        task = Task.from_info(kind, info, env.config.grid, PAPER)
        for planner in ("rs", "opt", "curve"):
            for crop in (32, None):
                cfg = config_for_model(model, planner=planner, crop=crop, **BUDGET)
                plan = plan_push(model, field_, task, cfg, seed=i)
                plans.append(
                    {
                        "scene": i,
                        "planner": planner,
                        "crop": crop,
                        "waypoints": plan.waypoints.tolist(),
                        "predicted_cost": plan.predicted_cost,
                    }
                )
    env.close()
    out = Path(__file__).with_name("single_push_plans.json")
    out.write_text(json.dumps({"budget": BUDGET, "scenes": scenes, "plans": plans}))


if __name__ == "__main__":
    main()
