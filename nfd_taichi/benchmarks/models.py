"""Compute of every dynamics model the planners run (the paper's Table 3): parameters,
GFLOP of one prediction with 50 and 200 objects, and seconds a planned push at the paper's
budget, RS and Opt (and the shipped NFD's Curve, unseeded and, given a policy checkpoint,
seeded by the learned policy, with a training step of the policy), all in one run on the
same scenes.

- models: the shipped NFD, the classic 6/12/24 NFD U-Net, DVF and DVF-improved (conv width
  8, 256 latent units, the trained baselines' size), the DPI-Net-style particle model
  (64 wide, 3 rounds, 3 cm relations) and OC (analytic, no parameters). The work of a
  prediction and of a search does not depend on the weights, so each architecture is timed
  as built from a seed (the shipped NFD with its own weights); a trained checkpoint of the
  same size times the same, and ``--baseline CHECKPOINT`` times a trained one's
  architecture in place of the built one of its kind.
- GFLOP a prediction (``FlopCounterMode``: 2 per multiply-add): a field model's is the
  same for any number of objects (the whole field; NFD's cropped window beside it); the
  particle model's grows with the relations, counted on a 1 cm lattice of 50 and of 200
  objects.
- time a push: ``ModelPlanner.plan`` on the first observation of dev-split gather scenes
  (an obstacle in every other one), after a warm-up push; the median over the scenes.
"""

from __future__ import annotations

import statistics
import time

import torch

from ..models import DPIModel, DVFModel, NFDModel, load_model
from ..models.checkpoint import CHECKPOINT_DIR
from ..planning import config_for_model
from ..policies import make_planner
from .planner import scene_observations

BUDGET = {"samples": 256, "refine": 256, "iters": 10}  # the paper's
QUICK_BUDGET = {"samples": 8, "refine": 2, "iters": 1}
OBJECTS = (50, 200)


def _frozen(model):
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    return model


def baseline_name(model) -> str:
    """The compute table's row name of a baseline model: DVF, DVF-improved or DPI."""
    if isinstance(model, DVFModel):
        return "DVF" if model.action == "vector" else "DVF-improved"
    if isinstance(model, DPIModel):
        return "DPI"
    raise ValueError(f"{type(model).__name__} is not a baseline (DVF, DVF-improved or DPI)")


def models(baselines: list[str] = ()) -> dict[str, object]:
    """Name -> model (frozen) of every architecture timed; OC's planner builds its own. Each
    checkpoint of ``baselines`` (DVF, DVF-improved or DPI) replaces the built model of its
    kind, so the table times the architecture trained and chosen (the DPI's width, rounds
    and radius)."""
    shipped = load_model()
    torch.manual_seed(0)
    info = dict(shipped.training_info)  # the 3 cm steps the planners plan for
    built = {
        "NFD (shipped)": shipped,
        "NFD 6/12/24 (classic)": load_model(CHECKPOINT_DIR / "nfd_6_12_24.pt"),
        "DVF": DVFModel(shipped.grid, "vector", 8, 256),
        "DVF-improved": DVFModel(shipped.grid, "field", 8, 256),
        "DPI": DPIModel(shipped.grid),
    }
    for path in baselines:
        model = load_model(path, shipped.grid)
        built[baseline_name(model)] = model
    for m in built.values():
        if not m.training_info:
            m.training_info = info
    return {k: _frozen(m) for k, m in built.items()}


def prediction_gflop(model) -> dict[str, float | None]:
    """GFLOP of one prediction with 50 and 200 objects (and NFD's in one 32-px window)."""
    if isinstance(model, DPIModel):
        return {f"{n}_objects": model.flops_per_prediction(n) / 1e9 for n in OBJECTS}
    whole = model.flops_per_prediction() / 1e9
    out = {f"{n}_objects": whole for n in OBJECTS}
    if isinstance(model, NFDModel):
        from ..grid import Grid

        g = model.grid
        window = Grid(size=g.resolution * 32, n=32, center=g.center)
        out["window"] = model.flops_per_prediction(window) / 1e9
    return out


def time_push(planner, cases, cfg) -> list[float]:
    times = []
    for k, (obs, task) in enumerate(cases):
        t0 = time.perf_counter()
        planner.plan(obs, task, cfg, seed=k)
        times.append(time.perf_counter() - t0)
    return times


SEEDED = "NFD (shipped), seeded by the policy"


def policy_and_data(policy_checkpoint: str) -> tuple:
    """``(net, training record, ExpertDataset)`` of a policy checkpoint and the expert file
    its record names; ``ValueError`` naming whichever is missing or damaged."""
    from ..data.expert import ExpertDataset
    from ..policies.transporter import load_policy

    net, record = load_policy(policy_checkpoint)
    path = record.get("data", {}).get("path")
    try:
        return net, record, ExpertDataset(str(path))
    except ValueError as e:
        raise ValueError(
            f"{policy_checkpoint}: its training data does not read ({e}); the policy's "
            "training step is timed on it (generate_data.py expert makes it)"
        ) from e


def policy_step_seconds(policy_checkpoint: str, steps: int = 5) -> dict:
    """Seconds of one imitation step of a trained policy (its batch size, the batch rotated
    as in training, Adam), from its weights, with denormals kept and flushed to zero (as
    ``train_transporter`` runs, and as Taichi's kernels leave the thread; left flushed);
    median of ``steps`` after a warm-up, each mode from the same weights. The batch is the
    first pushes of the expert file its record names."""
    from ..policies.transporter import dataset_tensors, losses, training_batch

    net, record, expert = policy_and_data(policy_checkpoint)
    data = dataset_tensors(expert)
    train = record["train"]
    batch = train["batch_size"]
    g = torch.Generator().manual_seed(0)
    x, s, e, hd = training_batch(data, torch.arange(batch), g)
    weights = {k: v.clone() for k, v in net.state_dict().items()}
    net.train().requires_grad_(True)

    def median_step() -> float:
        net.load_state_dict(weights)
        opt = torch.optim.Adam(net.parameters(), lr=train["lr"], weight_decay=train["weight_decay"])
        times = []
        for _ in range(steps + 1):
            t0 = time.perf_counter()
            la, lt = losses(net, x, s, e, hd)
            opt.zero_grad()
            (la + lt).backward()
            opt.step()
            times.append(time.perf_counter() - t0)
        return statistics.median(times[1:])

    torch.set_flush_denormal(False)
    kept = median_step()
    torch.set_flush_denormal(True)
    flushed = median_step()
    return {"batch": batch, "kept_s": kept, "flushed_s": flushed, "kept_vs_flushed": kept / flushed}


def run(
    quick: bool = False, policy_checkpoint: str | None = None, baselines: list[str] = ()
) -> dict:
    """Every model's rows; with ``policy_checkpoint`` (a ``train.py transporter`` policy)
    also NFD-Opt and NFD-Curve seeded by it (``--init transporter``), against the same
    searches unseeded in the same run; ``baselines``: checkpoints timed in place of the
    built baselines of their kind (``models``)."""
    budget = QUICK_BUDGET if quick else BUDGET
    built = models(baselines)
    shipped = built["NFD (shipped)"]
    cases = scene_observations(shipped, 2 if quick else 4)
    rows = []
    entries = [("NFD (shipped)", shipped, p, {}) for p in ("rs", "opt", "curve")]
    if policy_checkpoint is not None:
        seeded = {"init": "transporter", "policy_checkpoint": str(policy_checkpoint)}
        entries += [(SEEDED, shipped, p, seeded) for p in ("opt", "curve")]
    entries += [(name, m, p, {}) for name, m in built.items() if m is not shipped
                for p in ("rs", "opt")]  # fmt: skip
    entries += [("OC (analytic)", shipped, "oc-rs", {})]
    for name, model, planner_name, extra in entries:
        cfg = config_for_model(model, planner=planner_name, **budget, **extra)
        planner = make_planner(planner_name, model, cfg)
        warm = config_for_model(model, planner=planner_name, **QUICK_BUDGET, **extra)
        planner.plan(*cases[0], warm, seed=0)  # compile the kernels, size the allocator
        times = time_push(planner, cases, cfg)
        own = planner_name != "oc-rs"
        label = getattr(model, "label", name) if own else "OC (analytic)"
        row = {
            "model": name,
            "label": label + (", seeded by the policy" if name == SEEDED else ""),
            "planner": planner_name,
            "params": int(sum(p.numel() for p in model.parameters())) if own else 0,
            "gflop_per_prediction": prediction_gflop(model) if own else None,
            "median_s": statistics.median(times),
            "times_s": times,
        }
        rows.append(row)
        print(f"{name} {planner_name}: median {row['median_s']:.2f} s a push", flush=True)
    base = {r["planner"]: r["median_s"] for r in rows if r["model"] == "NFD (shipped)"}  # unseeded
    for r in rows:
        ref = base.get(r["planner"], base["rs"])
        r["time_vs_shipped_nfd"] = r["median_s"] / ref
    out = {"threads": torch.get_num_threads(), "scenes": len(cases), "budget": budget,
           "rows": rows}  # fmt: skip
    out["allocator"] = allocator_seconds(list(baselines), torch.get_num_threads(), budget)
    out["layout"] = layout_seconds(built["DVF"], cases[0], budget)
    if policy_checkpoint is not None:
        out["policy_step"] = policy_step_seconds(policy_checkpoint, 2 if quick else 5)
    return out


def _opt_planner(model, budget: dict):
    """The Opt planner of ``model`` at ``budget`` and its config."""
    cfg = config_for_model(model, planner="opt", **budget)
    return make_planner("opt", model, cfg), cfg


def _opt_push_seconds(
    name: str, baselines: list[str], threads: int, budget: dict, keep: bool,
    checkpoint: bool = True,
) -> tuple[str, float, float]:  # fmt: skip
    """In a fresh process: the label of model ``name``, the seconds of one Opt push of it on
    the first scene after a warm-up push, and the process's peak resident memory (GB); with
    the freed memory kept or with glibc's malloc untouched, and for the particle model with
    its steps checkpointed (``DPIModel.checkpoint_steps``) or every step's graph kept."""
    import resource

    if keep:
        from ..allocator import keep_freed_memory

        keep_freed_memory()
    torch.set_num_threads(threads)
    built = models(baselines)
    case = scene_observations(built["NFD (shipped)"], 1)[0]
    model = built[name]
    if isinstance(model, DPIModel):
        model.checkpoint_steps = checkpoint
    planner, cfg = _opt_planner(model, budget)
    planner.plan(*case, cfg, seed=0)  # compiles the kernels, grows the heap to its size
    seconds = time_push(planner, [case], cfg)[0]
    return model.label, seconds, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6


def allocator_seconds(baselines: list[str], threads: int, budget: dict) -> list[dict]:
    """One Opt push of each baseline that allocates large batch tensors (DPI, DVF), timed
    in a fresh process with glibc's malloc as it comes (each block above its mmap threshold
    mapped afresh and returned on free) and in another with the freed memory kept
    (``allocator.keep_freed_memory``, as every command runs): a process's heap remembers
    what ran before it, so each mode starts clean. The particle model also once with the
    freed memory kept and every step's graph kept for the backward instead of recomputed
    (``graph_kept_s``): the time and peak memory its step checkpoints trade."""
    import multiprocessing as mp

    out = []
    with mp.get_context("spawn").Pool(1, maxtasksperchild=1) as pool:
        for name in ("DPI", "DVF"):
            modes = [("returned_s", False, True), ("kept_s", True, True)]
            if name == "DPI":
                modes.append(("graph_kept_s", True, False))
            seconds, peak = {}, {}
            for mode, keep, checkpoint in modes:
                args = (name, list(baselines), threads, budget, keep, checkpoint)
                label, seconds[mode], peak[mode] = pool.apply(_opt_push_seconds, args)
            out.append({"model": label, "planner": "opt", **seconds, "peak_gb": peak,
                        "returned_vs_kept": seconds["returned_s"] / seconds["kept_s"]})  # fmt: skip
            print(f"{name} opt, freed memory returned / kept: {seconds['returned_s']:.2f} / "
                  f"{seconds['kept_s']:.2f} s", flush=True)  # fmt: skip
            if "graph_kept_s" in seconds:
                print(f"{name} opt, every step's graph kept: {seconds['graph_kept_s']:.2f} s, "
                      f"peak {peak['graph_kept_s']:.1f} GB against {peak['kept_s']:.1f} GB",
                      flush=True)  # fmt: skip
    return out


def layout_seconds(model, case, budget: dict, repeats: int = 2) -> dict:
    """Seconds of one Opt push of a DVF (on the first scene) with its convolution weights
    channels-last, as the model builds them, and in torch's default layout; the two
    alternated ``repeats`` times in this process, the median of each kept."""
    planner, cfg = _opt_planner(model, budget)
    times: dict[str, list[float]] = {"channels_last_s": [], "default_s": []}
    layouts = (("default_s", torch.contiguous_format), ("channels_last_s", torch.channels_last))
    try:
        for _ in range(repeats):
            for key, layout in layouts:
                model.to(memory_format=layout)
                times[key] += time_push(planner, [case], cfg)
    finally:
        model.to(memory_format=torch.channels_last)
    out = {k: statistics.median(v) for k, v in times.items()}
    out["model"] = model.label
    out["default_vs_channels_last"] = out["default_s"] / out["channels_last_s"]
    print(f"DVF opt, default / channels-last weights: {out['default_s']:.2f} / "
          f"{out['channels_last_s']:.2f} s", flush=True)  # fmt: skip
    return out


def report_body(results: dict) -> str:
    from ..reports import markdown_table

    def gflop(r: dict, key: str) -> str:
        g = r["gflop_per_prediction"]
        return "–" if g is None or g.get(key) is None else f"{g[key]:.3g}"

    headers = ["model", "planner", "params", "GFLOP / prediction, 50 objects", "200 objects",
               "NFD 32-px window", "median s / push", "time ÷ shipped NFD's"]  # fmt: skip
    body = [[r["label"], r["planner"], f"{r['params']:,}", gflop(r, "50_objects"),
             gflop(r, "200_objects"), gflop(r, "window"), f"{r['median_s']:.2f}",
             f"{r['time_vs_shipped_nfd']:.1f}×"] for r in results["rows"]]  # fmt: skip
    note = (
        f"\n{results['scenes']} dev-split gather scenes (every other one with an obstacle), "
        f"{results['threads']} torch threads, budget {results['budget']} plus the short-push "
        "group. Field models roll out 32-px windows where they can (NFD), else the whole "
        "field; the particle models plan on the true object positions, rendered into fields. "
        "Each time ratio is against the unseeded shipped NFD's same search; OC's against NFD-RS. The paper's Table 3: DPI 3.91e5 params, 0.753 / "
        "8.43 GFLOP at 50 / 200 particles; DVF 6.95e7, 0.162 / 0.162; NFD 1.53e4, 7.36e-3 / "
        "7.36e-3.\n"
    )
    for a in results.get("allocator", []):
        note += (
            f"\n{a['model']}-{a['planner'].capitalize()}, one push of the first scene, each "
            "mode in a fresh process: "
            f"{a['returned_s']:.2f} s with glibc's malloc as it comes (each large block "
            f"mmapped afresh), {a['kept_s']:.2f} s with the freed memory kept for reuse, as "
            f"every command runs ({a['returned_vs_kept']:.1f}×); peak memory "
            f"{a['peak_gb']['returned_s']:.1f} / {a['peak_gb']['kept_s']:.1f} GB.\n"
        )
        if "graph_kept_s" in a:
            note += (
                f"\n{a['model']}-{a['planner'].capitalize()}, the same push with the freed "
                "memory kept and every step's graph kept for the backward instead of each step "
                f"recomputed there: {a['graph_kept_s']:.2f} s against {a['kept_s']:.2f} s, peak "
                f"memory {a['peak_gb']['graph_kept_s']:.1f} GB against "
                f"{a['peak_gb']['kept_s']:.1f} GB.\n"
            )
    lay = results.get("layout")
    if lay:
        note += (
            f"\n{lay['model']}-Opt, one push of the first scene, the two layouts alternated in "
            f"one process: {lay['default_s']:.2f} s with torch's default layout of its "
            f"convolution weights, {lay['channels_last_s']:.2f} s channels-last, as the model "
            f"builds them ({lay['default_vs_channels_last']:.1f}×).\n"
        )
    step = results.get("policy_step")
    if step:
        note += (
            f"\nA training step of the policy (batch {step['batch']}) from its trained weights: "
            f"{step['kept_s']:.2f} s with denormals kept, {step['flushed_s']:.2f} s flushed to "
            f"zero ({step['kept_vs_flushed']:.1f}×); the policy trains flushed.\n"
        )
    return markdown_table(headers, body) + note
