"""Prediction accuracy on held-out episodes: NFD vs DVF vs DVF-improved vs the particle models
(paper Fig. 4a, Table 5); a particle model (OC, the GNN) predicts each push from the recorded
objects at its start and is scored on its rendered prediction (``predict_fields``).

Single-step MSE: every held-out transition predicted from its true ``s_t``. Sequential MSE:
every held-out push rolled out from its first field along its recorded poses, every predicted
field compared with the simulated one (mean over all steps and pixels). Push-end MSE: the
last field of each push, predicted from its first in one prediction or step by step, the
comparison single-prediction and step models share.

The training-set size sweep that scores models trained here is ``size_sweep``'s.
"""

from __future__ import annotations

import math
import os

import numpy as np
import torch

from ..models.checkpoint import model_stride
from ..training.data import EXTRA_ID_OFFSET, load_transitions, stride_pairs, strided, whole_pushes


def particle_model(model) -> bool:
    """Whether ``model`` predicts object centres (``move_objects``: OC, and the particle GNN
    behind the field interface), scored by rendering them as the planner does."""
    return hasattr(model, "move_objects")


def predict_fields(model, dataset, first: np.ndarray, poses: np.ndarray, **options) -> torch.Tensor:
    """The fields ``[B, T, H, W]`` ``model`` predicts along ``poses [B, T+1, 3]`` from the
    rows ``first [B]``: a field model from their ``s_t`` (``options``: its rollout's crop); a
    particle model from their recorded objects (``objects_t``), its predicted centres
    rendered with the recorded yaws (the particle models predict centres only)."""
    pose = torch.from_numpy(poses.astype(np.float32))
    if not particle_model(model):
        s0 = torch.from_numpy(dataset.s_t[first].astype(np.float32))
        if getattr(model, "takes_obstacle", False) and "obstacle" in getattr(dataset, "names", ()):
            # the scene's obstacle, as the planner hands it over
            options = {**options, "blocked": torch.from_numpy(dataset.obstacle[first]).float()}
        return model.rollout(s0, pose, **options)
    if options:
        raise ValueError(f"{model.label} predicts whole fields: no cropped rollouts")
    objects = torch.from_numpy(dataset.objects_t[first].astype(np.float64))
    xy = model.move_objects(objects[..., :2], pose.double())
    frames = [model.render_objects(xy[:, t].double(), objects[..., 2]) for t in range(xy.shape[1])]
    return torch.stack(frames, 1).float()


def render_recorded(model, dataset, rows: np.ndarray) -> torch.Tensor:
    """The recorded objects after each step of ``rows [...]`` (``objects_t1``) rendered as
    the particle ``model`` renders its predictions, ``[..., H, W]``."""
    objects = torch.from_numpy(dataset.objects_t1[rows].astype(np.float64))
    return model.render_objects(objects[..., :2], objects[..., 2]).float()


@torch.no_grad()
def particle_single_mse(model, dataset, rows: np.ndarray, max_batch: int = 256) -> float:
    """Mean squared error per pixel of one prediction of the particle ``model`` (its stride of
    recorded steps) from every held-out row's recorded objects, rendered, against the
    recorded field; the particle counterpart of ``single_step_mse`` on ``strided`` data."""
    rows = np.asarray(rows, dtype=np.int64)
    i, j = stride_pairs(dataset.episode[rows], dataset.push[rows], dataset.step[rows],
                        model_stride(model))  # fmt: skip
    if i.size == 0:
        raise ValueError("no push among the given rows spans one prediction")
    i, j = rows[i], rows[j]
    total = 0.0
    for a in range(0, len(i), max_batch):
        ia, ja = i[a : a + max_batch], j[a : a + max_batch]
        poses = np.stack([dataset.x_t[ia], dataset.x_t1[ja]], 1)
        pred = predict_fields(model, dataset, ia, poses)[:, 0]
        total += float(((pred - torch.from_numpy(dataset.s_t1[ja])) ** 2).sum())
    return total / (len(i) * int(np.prod(dataset.s_t1.shape[1:])))


@torch.no_grad()
def sequential_mse(
    model,
    dataset,
    rows: np.ndarray,
    max_batch: int = 128,
    crop: tuple[int, int] | None = None,
    every: int | None = None,
) -> dict[str, float]:
    """Roll out every push among ``rows`` from its first field; MSE over all predicted fields.

    Returns ``{"seq_mse", "seq_mse_se", "final_mse", "pushes", "fields", "mass_ratio",
    "true_mass_ratio"}`` (``seq_mse_se``: the standard error over pushes; ``final_mse``: last
    field of each push only; the mass ratios: the predicted and the simulated push-end field's
    mass over the start's, ``{"mean", "min", "max"}`` over pushes); for a
    particle model (``particle_model``) also ``seq_mse_render_floor``, the same fields scored
    against the recorded objects rendered as the model renders its own (what a perfect
    particle prediction scores). With
    ``crop = (size, margin)`` the rollouts are cropped as the planner rolls out
    (``NFDModel.rollout``). For full rollouts of models with ``drift`` (NFD) also:
    ``seq_mse_drift_corrected`` (the no-pusher rollout subtracted, as the planner does without
    crops), ``drift_l1`` (mean Σ|drift| at the last step) and ``change_l1`` (mean
    Σ|s_T − s_0| of the simulated pushes), in pixels of mass.

    A model of stride ``k`` (``model_stride``) steps along every ``k``-th recorded pose;
    its fields are compared at every ``every``-th recorded step (default ``k``; a multiple
    of it), each push cut to a whole number of them, so models of different strides are
    compared on the same fields with the same ``every``.
    """
    k = model_stride(model)
    every = k if every is None else int(every)
    if every < 1 or every % k:
        raise ValueError(
            f"every must be a positive multiple of the model's stride {k}, got {every}"
        )
    model.eval()
    pushes = dataset.pushes(rows)
    if not pushes:
        raise ValueError("no pushes among the given rows")
    by_len: dict[int, list[np.ndarray]] = {}
    for p in pushes:
        if len(p) >= every:
            p = p[: len(p) // every * every]
            by_len.setdefault(len(p), []).append(p)
    if not by_len:
        raise ValueError(f"no push among the given rows has {every} steps")
    particles = particle_model(model)
    s_t, s_t1, x_t, x_t1 = dataset.s_t, dataset.s_t1, dataset.x_t, dataset.x_t1
    total, count, final, n_push, per_push = 0.0, 0, 0.0, 0, []
    ratio, true_ratio = [], []
    has_drift = hasattr(model, "drift") and crop is None and not particles
    options = {} if crop is None else {"crop": crop[0], "crop_margin": crop[1]}
    corrected, drift_l1, change_l1, floor = 0.0, 0.0, 0.0, 0.0
    for _, group in sorted(by_len.items()):
        for a in range(0, len(group), max_batch):
            rows_ = np.stack(group[a : a + max_batch])  # [B, T] rows in step order
            s0 = torch.from_numpy(s_t[rows_[:, 0]].astype(np.float32))
            ends = rows_[:, k - 1 :: k]  # the recorded steps the model's predictions end on
            poses = np.concatenate([x_t[rows_[:, :1]], x_t1[ends]], 1)  # [B, T/k + 1, 3]
            pred = predict_fields(model, dataset, rows_[:, 0], poses, **options)
            pred = pred[:, every // k - 1 :: every // k]
            idx = rows_[:, every - 1 :: every]
            target = torch.from_numpy(s_t1[idx].astype(np.float32))
            err = (pred - target) ** 2
            per_push += err.mean((1, 2, 3)).tolist()
            m0 = s0.sum((1, 2)).clamp(min=1e-9)
            ratio += (pred[:, -1].sum((1, 2)) / m0).tolist()
            true_ratio += (target[:, -1].sum((1, 2)) / m0).tolist()
            total += float(err.sum())
            count += err.numel()
            final += float(err[:, -1].mean((-1, -2)).sum())
            n_push += len(idx)
            if particles:
                floor += float(((render_recorded(model, dataset, idx) - target) ** 2).sum())
            if has_drift:
                drift = model.drift(s0, ends.shape[1])[:, every // k - 1 :: every // k]
                corrected += float(((pred - drift - target) ** 2).sum())
                drift_l1 += float(drift[:, -1].abs().sum())
                change_l1 += float((target[:, -1] - s0).abs().sum())
    out = {
        "seq_mse": total / count,
        "seq_mse_se": float(np.std(per_push, ddof=1) / np.sqrt(len(per_push)))
        if len(per_push) > 1
        else float("nan"),
        "final_mse": final / n_push,
        "pushes": n_push,
        "fields": count // (s0.shape[-1] * s0.shape[-2]),
        "mass_ratio": _spread(ratio),
        "true_mass_ratio": _spread(true_ratio),
    }
    if particles:
        out["seq_mse_render_floor"] = floor / count
    if has_drift:
        out.update(
            seq_mse_drift_corrected=corrected / count,
            drift_l1=drift_l1 / n_push,
            change_l1=change_l1 / n_push,
        )
    return out


def _spread(values: list[float]) -> dict[str, float]:
    v = np.asarray(values, dtype=np.float64)
    return {"mean": float(v.mean()), "min": float(v.min()), "max": float(v.max())}


def whole_push_model(model) -> bool:
    """Whether one prediction of ``model`` spans a whole push (``TrainConfig.whole_push``,
    the paper's "single prediction")."""
    return bool(getattr(model, "training_info", {}).get("whole_push"))


@torch.no_grad()
def push_end_mse(model, dataset, rows: np.ndarray, max_batch: int = 128) -> dict[str, float]:
    """Every push among ``rows`` predicted from its first field to its last recorded one,
    the comparison single-prediction and step models share: one prediction for a whole-push
    model, else steps of the model's stride along the recorded poses (the last step shorter
    where the push's length is not a multiple of it).

    Returns ``{"end_mse", "end_mse_se", "pushes"}``: MSE per pixel of the last field, ± the
    standard error over pushes."""
    model.eval()
    pushes = dataset.pushes(rows)
    if not pushes:
        raise ValueError("no pushes among the given rows")
    by_len: dict[int, list[np.ndarray]] = {}
    for p in pushes:
        by_len.setdefault(len(p), []).append(p)
    per_push: list[float] = []
    for _, group in sorted(by_len.items()):
        for a in range(0, len(group), max_batch):
            rows_ = np.stack(group[a : a + max_batch])  # [B, n] rows in step order
            pred = predict_push_end(model, dataset, rows_)
            target = torch.from_numpy(dataset.s_t1[rows_[:, -1]].astype(np.float32))
            per_push += ((pred - target) ** 2).mean((-1, -2)).tolist()
    se = float(np.std(per_push, ddof=1) / np.sqrt(len(per_push))) if len(per_push) > 1 else math.nan
    return {"end_mse": float(np.mean(per_push)), "end_mse_se": se, "pushes": len(per_push)}


@torch.no_grad()
def predict_push_end(model, dataset, rows: np.ndarray) -> torch.Tensor:
    """The last field ``[B, H, W]`` of pushes of equal length (``rows [B, n]``, in step
    order) predicted from their first: one prediction for a whole-push model, else steps of
    the model's stride along the recorded poses, the last shorter where ``n`` is not a
    multiple of it."""
    n, k = rows.shape[1], model_stride(model)
    steps = [n - 1] if whole_push_model(model) else sorted({*range(k - 1, n, k), n - 1})
    poses = np.concatenate([dataset.x_t[rows[:, :1]], dataset.x_t1[rows[:, steps]]], 1)
    return predict_fields(model, dataset, rows[:, 0], poses)[:, -1]


def evaluate_model(
    model, dataset, val_rows: np.ndarray, val, every: int | None = None
) -> dict[str, float]:
    """Single-step MSE (one prediction, over the model's stride or, for a whole-push model,
    over whole pushes), sequential MSE (at every ``every``-th step, see ``sequential_mse``;
    none for a whole-push model, whose one prediction has no steps between) and the MSE of
    each push's end field (``push_end_mse``) of ``model`` on the held-out rows."""
    from ..training.loop import single_step_mse

    if particle_model(model):
        out = {"single_mse": particle_single_mse(model, dataset, val_rows)}
        out.update(sequential_mse(model, dataset, val_rows, every=every))
    elif whole_push_model(model):
        out = {"single_mse": single_step_mse(model, whole_pushes(val))}
    else:
        out = {"single_mse": single_step_mse(model, strided(val, model_stride(model)))}
        out.update(sequential_mse(model, dataset, val_rows, every=every))
    out.update(push_end_mse(model, dataset, val_rows))
    return out


def identity_baseline(dataset, val_rows: np.ndarray, val, every: int = 1) -> dict[str, float]:
    """The "nothing moves" predictor (s_{t+1} = s_t), the floor any model must beat; its
    sequential MSE on the fields ``sequential_mse(..., every=every)`` compares, and the
    simulated push-end field's mass over the start's (``true_mass_ratio``)."""
    single = float(((val.s_t - val.s_t1) ** 2).mean())
    total, count, end, ratio = 0.0, 0, [], []
    for p in dataset.pushes(val_rows):
        s0 = dataset.s_t[p[0]]
        end.append(float(((dataset.s_t1[p[-1]] - s0) ** 2).mean()))
        ratio.append(float(dataset.s_t1[p[-1]].sum()) / max(float(s0.sum()), 1e-9))
        ends = p[: len(p) // every * every][every - 1 :: every]
        if len(ends) == 0:
            continue
        err = (dataset.s_t1[ends] - s0[None]) ** 2
        total += float(err.sum())
        count += err.size
    return {
        "single_mse": single,
        "seq_mse": total / count,
        "end_mse": float(np.mean(end)),
        "true_mass_ratio": _spread(ratio),
    }


def held_out_rows(dataset, model, val_fraction: float, seed: int) -> np.ndarray:
    """Rows of the episodes ``model`` never trained on (``training_info["train_episodes"]``,
    the ids of the file it names as ``dataset`` and, offset by ``EXTRA_ID_OFFSET``, of its
    ``extra_datasets``; every row of a file it did not train on), else the validation split
    of ``split_by_episode(val_fraction, seed)``."""
    info = getattr(model, "training_info", {})
    seen = info.get("train_episodes")
    if seen is None:
        return dataset.split_by_episode(val_fraction, seed)[1]
    seen = np.asarray(seen, dtype=np.int64)
    files = [info.get("dataset"), *info.get("extra_datasets", [])]
    here = [k for k, f in enumerate(files) if f is not None and _same_file(f, dataset.path)]
    if not here and "extra_datasets" not in info:  # a run of one file: its ids, whatever the path
        here = [0]
    mine = np.concatenate([seen[(seen >= k * EXTRA_ID_OFFSET) & (seen < (k + 1) * EXTRA_ID_OFFSET)]
                           - k * EXTRA_ID_OFFSET for k in here] or [np.zeros(0, np.int64)])  # fmt: skip
    return np.flatnonzero(~np.isin(dataset.episode, mine))


def _same_file(a, b) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.abspath(a) == os.path.abspath(b)


def check_model_fits_data(model, dataset) -> None:
    """``ValueError`` unless ``model`` renders the grid and pusher ``dataset`` was recorded
    with (otherwise every prediction sees another blade than the one that moved the objects)."""
    if model.grid != dataset.grid:
        raise ValueError(f"the model is for {model.grid}, {dataset.path} for {dataset.grid}")
    pusher = dataset.pusher
    ours = (float(model.pusher_length), float(model.pusher_thickness))
    theirs = (pusher["length"], pusher["thickness"])
    if not all(math.isclose(a, b, rel_tol=1e-6) for a, b in zip(ours, theirs, strict=True)):
        raise ValueError(
            f"the model renders a {ours[0]} x {ours[1]} m pusher, {dataset.path} was recorded "
            f"with {theirs[0]} x {theirs[1]} m"
        )


def ready_for_data(model, dataset) -> None:
    """Check ``model`` fits the recording (``check_model_fits_data``) and give a particle
    model the footprint of the recording's objects."""
    check_model_fits_data(model, dataset)
    if particle_model(model):
        from ..sim.bodies import footprint_radius

        objects = dataset.meta["objects"]
        model.use_footprint(footprint_radius(objects["kind"], objects["size"]), objects["kind"])


def evaluate_checkpoint(
    model,
    dataset,
    val_fraction: float = 0.1,
    seed: int = 0,
    all_rows: bool = False,
    crops: list[tuple[int, int]] = (),
    every: int | None = None,
) -> dict:
    """Single-step, sequential and push-end MSE (``evaluate_model``) of a trained ``model``
    and of "nothing moves" on the held-out episodes (``held_out_rows``; every row with
    ``all_rows``, for a file the model never saw), and the sequential MSE of each cropped
    rollout ``(size, margin)`` in ``crops`` (under ``"crop{size}m{margin}"``), on the
    fields of every ``every``-th step (``sequential_mse``; only for a step-by-step model
    with cropped rollouts, ``rollout_windows``); a
    model made for another grid or pusher than the data's raises ``ValueError``."""
    ready_for_data(model, dataset)
    if all_rows:
        rows = np.arange(len(dataset))
    else:
        rows = held_out_rows(dataset, model, val_fraction, seed)
    val = load_transitions(dataset, rows)
    every = model_stride(model) if every is None else int(every)
    res = evaluate_model(model, dataset, rows, val, every)
    cropped = hasattr(model, "rollout_windows") and not whole_push_model(model)
    for size, margin in crops if cropped else []:
        res[f"crop{size}m{margin}"] = sequential_mse(
            model, dataset, rows, crop=(size, margin), every=every
        )
    res["identity"] = identity_baseline(dataset, rows, val, every)
    res["stride"] = "push" if whole_push_model(model) else model_stride(model)
    res["every"] = every
    res["label"] = getattr(model, "label", type(model).__name__)
    if hasattr(model, "flops_per_prediction"):
        res["params"] = int(model.num_parameters())
        res["flops_per_prediction"] = int(model.flops_per_prediction())
    elif hasattr(model, "dpi"):  # the particle GNN, counted at the data's number of objects
        res["params"] = int(model.dpi.num_parameters())
        k = int(dataset.meta["objects"]["num_objects"])
        res["flops_per_prediction"] = int(model.dpi.flops_per_prediction(k))
    elif particle_model(model):
        res["params"] = 0
    res["held_out"] = {
        "transitions": len(rows),
        "episodes": int(len(np.unique(val.episode))),
        "pushes": len(dataset.pushes(rows)),
    }
    return res


def prediction_model(spec: str, dataset):
    """The model ``evaluate_checkpoint`` scores for ``spec``: ``"oc"`` the analytic OC model
    with the data's pusher; else the checkpoint at that path (``load_model``), a particle
    GNN behind the field interface (``DPIFieldModel``, the camera's footprints)."""
    from ..models import load_model
    from ..models.dpi import DPIFieldModel
    from ..models.oc import OCModel

    if spec == "oc":
        pusher = dataset.pusher
        return OCModel(dataset.grid, pusher["length"], pusher["thickness"],
                       pusher.get("waypoint_spacing"))  # fmt: skip
    model = load_model(spec, dataset.grid)
    return DPIFieldModel(model, dataset.grid) if hasattr(model, "step_particles") else model


# the size sweep's names, importable from here too (imported when asked for: the sweep
# imports this module's metrics)
_SWEEP_NAMES = ("check_same_recording", "prediction_sweep", "sweep_runs")


def __getattr__(name: str) -> object:
    if name in _SWEEP_NAMES:
        from . import size_sweep

        return getattr(size_sweep, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
