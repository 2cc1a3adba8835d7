"""Compute of the learned policies beside the search they stand in for: parameters, GFLOP
and seconds a call (one planned push), and the same for the shipped NFD's Opt search at
the paper's budget on the same scenes, in the same run.

- policies: every shipped learned policy checkpoint (the Transporter and diffusion policies
  at 1k and 10k expert pushes) or those named (``--policy``);
- a call: ``planner.plan`` on the first observation of dev-split gather scenes (an obstacle
  in every other one), after a warm-up call; GFLOP by ``FlopCounterMode`` (2 per
  multiply-add) over the same call; the median over the scenes.
"""

from __future__ import annotations

import statistics

import torch
from torch.utils.flop_counter import FlopCounterMode

from ..models import load_model
from ..models.checkpoint import CHECKPOINT_DIR
from ..planning import config_for_model
from ..policies import make_planner
from ..policies.learned import file_tag, load_learned, policy_kind
from .models import BUDGET, QUICK_BUDGET, time_push
from .planner import scene_observations

SHIPPED = ("transporter_1k.pt", "transporter_10k.pt", "diffusion_1k.pt", "diffusion_10k.pt")


def shipped_policies() -> list[str]:
    """The shipped learned policy checkpoints that exist."""
    return [str(CHECKPOINT_DIR / n) for n in SHIPPED if (CHECKPOINT_DIR / n).is_file()]


def _gflop(planner, case, cfg) -> float:
    counter = FlopCounterMode(display=False)
    with counter:
        planner.plan(*case, cfg, seed=0)
    return counter.get_total_flops() / 1e9


def run(quick: bool = False, policies: list[str] | None = None) -> dict:
    """A row a learned policy and one for the shipped NFD-Opt (this module's docstring)."""
    model = load_model()
    for p in model.parameters():
        p.requires_grad_(False)
    cases = scene_observations(model, 2 if quick else 4)
    budget = QUICK_BUDGET if quick else BUDGET
    entries = [("opt", None)]  # the reference: the shipped NFD's search
    entries += [(policy_kind(path), path) for path in policies or shipped_policies()]
    rows = []
    for planner_name, path in entries:
        extra = {} if path is None else {"policy_checkpoint": str(path)}
        cfg = config_for_model(model, planner=planner_name, **budget, **extra)
        planner = make_planner(planner_name, model, cfg)
        planner.plan(*cases[0], cfg, seed=0)  # warm-up: kernels, imports, allocator
        times = time_push(planner, cases, cfg)
        if path is None:
            params = int(sum(p.numel() for p in model.parameters()))
            label = (
                f"{model.label}, Opt at {budget['samples']}/{budget['refine']}/{budget['iters']}"
            )
        else:
            net, record = load_learned(planner_name, path)
            params = int(sum(p.numel() for p in net.parameters()))
            pushes = record.get("train_pushes", 0) + record.get("val_pushes", 0)
            label = f"{planner_name} {file_tag(path)}, {pushes} expert pushes"
        row = {
            "label": label, "planner": planner_name, "checkpoint": None if path is None else str(path),
            "params": params, "gflop_per_call": _gflop(planner, cases[0], cfg),
            "median_s": statistics.median(times), "times_s": times,
        }  # fmt: skip
        rows.append(row)
        print(f"{label}: {row['gflop_per_call']:.3g} GFLOP, median {row['median_s']:.3f} s a call",
              flush=True)  # fmt: skip
    ref = rows[0]
    for r in rows:
        r["time_vs_nfd_opt"] = r["median_s"] / ref["median_s"]
        r["gflop_vs_nfd_opt"] = r["gflop_per_call"] / ref["gflop_per_call"]
    return {"threads": torch.get_num_threads(), "scenes": len(cases), "budget": budget,
            "rows": rows}  # fmt: skip


def report_body(results: dict) -> str:
    from ..reports import markdown_table

    headers = ["planner", "params", "GFLOP / call", "÷ NFD-Opt's", "median s / call",
               "÷ NFD-Opt's"]  # fmt: skip
    body = [[r["label"], f"{r['params']:,}", f"{r['gflop_per_call']:.3g}",
             f"{r['gflop_vs_nfd_opt']:.2g}×", f"{r['median_s']:.3f}",
             f"{r['time_vs_nfd_opt']:.2g}×"] for r in results["rows"]]  # fmt: skip
    return markdown_table(headers, body) + (
        f"\n{results['scenes']} dev-split gather scenes (every other one with an obstacle), "
        f"{results['threads']} torch threads. A call is one planned push: the Transporter scores "
        "its start pixels and the ends of the best; the diffusion policy encodes the scene once "
        "and denoises its draws over its DDIM steps; NFD-Opt refines every draw through the "
        "model for its Adam steps.\n"
    )
