"""The options of each ``evaluate.py`` subcommand, one function a subcommand, and the
argument types they read."""

from __future__ import annotations

import argparse

from ..evaluation.rollout_config import PRESETS, SETTINGS, RolloutConfig
from ..evaluation.seeds import SPLITS
from ..evaluation.summary import PAIR_FIELDS
from ..models import MODELS
from ..planning import ALL_PLANNERS, PLANNERS, PlannerConfig
from ..sim.env import DEFAULT_SIZES, OBSERVATIONS, EnvConfig
from .common import (
    DROP_FRICTION_HELP,
    FRICTION_HELP,
    PUSH_SPEED_HELP,
    HelpFormatter,
    add_backend_arguments,
    add_device_argument,
    add_planner_arguments,
    add_threads_argument,
    add_weight_argument,
    add_workspace_argument,
    comma_list,
    non_negative_float,
    number_list,
    positive_float,
    positive_int,
    size_range,
)


def model_rate(text: str) -> tuple[str, float]:
    """An argparse type: ``MODEL=LR``, a model's own learning rate."""
    name, sep, value = text.partition("=")
    try:
        lr = float(value)
    except ValueError:
        lr = float("nan")
    if not sep or name not in MODELS or not lr > 0:
        raise argparse.ArgumentTypeError(f"{text!r}: expected MODEL=LR, MODEL among {MODELS}")
    return name, lr


def crop_pair(text: str) -> tuple[int, int]:
    """An argparse type: ``SIZE:MARGIN`` of a cropped rollout (pixels)."""
    size, sep, margin = text.partition(":")
    try:
        if not sep:
            raise ValueError
        out = (positive_int(size), int(margin))
    except (ValueError, argparse.ArgumentTypeError) as e:
        raise argparse.ArgumentTypeError(f"{text!r}: expected SIZE:MARGIN like 32:4") from e
    if out[1] < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: the margin must be non-negative")
    return out


def add_rollout_parser(sub: argparse._SubParsersAction) -> None:
    """The options of ``rollout``: settings, planners, trials and the scene."""
    d = RolloutConfig()
    r = sub.add_parser(
        "rollout",
        help="closed-loop pushing in pybullet (paper Tables 2, 4)",
        description="Closed-loop rollouts: random piles and goals, planners × settings, "
        "on a seed split. Resumable; OUT/report.{md,json} after every trial.",
        formatter_class=HelpFormatter,
    )
    r.add_argument("--settings", type=comma_list(tuple(SETTINGS)), default=d.settings,
                   help=f"comma-separated subset of {','.join(SETTINGS)}")  # fmt: skip
    r.add_argument("--planners", type=comma_list(ALL_PLANNERS), default=d.planners,
                   help="planners for gather (with and without an obstacle); expert: scripted, "
                   "from the true object positions; oc-rs: the rs search through the "
                   "object-centric analytic model (OC) on them; oc-opt: opt through the "
                   "soft OC")  # fmt: skip
    r.add_argument("--other-planners", type=comma_list(ALL_PLANNERS), default=d.other_planners,
                   help="planners for split and spread (expert: split only)")  # fmt: skip
    r.add_argument("--split", choices=sorted(SPLITS), default=d.split,
                   help="scene seeds: dev for tuning, test for reported tables")  # fmt: skip
    r.add_argument("--trials", type=positive_int, default=d.trials, help="trials 0..TRIALS-1")
    r.add_argument("--first-trial", type=int, default=d.first_trial,
                   help="start at this trial (split one evaluation over processes)")  # fmt: skip
    r.add_argument("--pushes", type=positive_int, default=d.pushes, help="pushes a trial")
    r.add_argument("--keep-going", action="store_true",
                   help="go on pushing after full success (a trial stops there by default)")  # fmt: skip
    e = EnvConfig()
    g = r.add_argument_group("scene (zero-shot changes to the training scene)")
    g.add_argument(
        "--objects", choices=sorted(DEFAULT_SIZES), default=e.objects, help="object kind"
    )
    g.add_argument("--num-objects", type=positive_int, default=e.num_objects, help="objects")
    g.add_argument("--object-size", type=float, help="object size, m (None: the kind's default)")
    g.add_argument("--size-range", type=size_range, metavar="LO-HI",
                   help="draw each object's size in LO-HI m (its mass scaling with the volume "
                   "from --mass at --object-size), e.g. 0.006-0.015")  # fmt: skip
    g.add_argument("--pusher-length", type=float, default=e.pusher_length,
                   help="blade length, m (the model renders the same blade)")  # fmt: skip
    g.add_argument("--mass", type=float, default=e.mass, help="object mass, kg")
    g.add_argument("--friction", type=float, default=e.friction, help=FRICTION_HELP)
    g.add_argument("--drop-friction", type=non_negative_float, metavar="FRICTION",
                   help=DROP_FRICTION_HELP + "; with --preset, in each of its scenes")
    g.add_argument("--push-speed", type=positive_float, default=e.push_speed,
                   help=PUSH_SPEED_HELP)
    g.add_argument("--settle-after-push", action="store_true",
                   help="after each push's lift, wait until every object rests before the "
                   "field is observed (a slippery table's cubes slide on)")  # fmt: skip
    g.add_argument("--observation", choices=OBSERVATIONS, default=e.observation,
                   help="the planner's field: the segmentation render, or the one perceived "
                   "in the RGB-D camera's image (costs and success stay true)")  # fmt: skip
    add_workspace_argument(g)
    g.add_argument("--preset", choices=sorted(PRESETS),
                   help="run each scene of a preset instead: " + "; ".join(
                       f"{k}: {', '.join(v)}" for k, v in PRESETS.items()))  # fmt: skip
    add_planner_arguments(r)
    add_weight_argument(r)
    r.add_argument("--checkpoint", help="model checkpoint (None: the shipped one)")
    r.add_argument("--out", required=True, help="folder of trials.jsonl, config.json, report")
    add_threads_argument(r, 1)
    add_device_argument(r)
    add_backend_arguments(r, "trials")


def add_summarize_parser(sub: argparse._SubParsersAction) -> None:
    """The options of ``summarize``: the sources, the report and the records kept."""
    s = sub.add_parser(
        "summarize",
        help="one report over the trials of one or more rollout folders",
        description="Summarize the trials.jsonl of one or more rollout folders into one "
        "report (means ± standard errors); --paired adds success differences against the "
        "same trials of a base folder.",
        formatter_class=HelpFormatter,
    )
    s.add_argument("dirs", nargs="+", metavar="SOURCE",
                   help="rollout folders (their trials.jsonl) or .jsonl[.gz] record files")  # fmt: skip
    s.add_argument("--report", required=True, help="report stem: writes STEM.md and STEM.json")
    s.add_argument("--paired", metavar="BASE", nargs="+",
                   help="base rollout folders or record files to pair the trials with")  # fmt: skip
    s.add_argument("--archive", metavar="FILE.jsonl.gz",
                   help="also write every record, gzipped, for later pairing and resuming")  # fmt: skip
    s.add_argument("--policies", nargs="+", metavar="CKPT",
                   help="add what these learned policies cost: expert pushes, parameters, "
                   "epochs and training time")  # fmt: skip
    s.add_argument("--worst-figures", action="store_true",
                   help="add each row's worst trial with its episode figure (STEM_worst/)")  # fmt: skip
    s.add_argument("--where", action="append", default=[], metavar="FIELD=VALUE[|VALUE]",
                   help="keep the records whose field (a dotted path, e.g. setting=far|gather, "
                   "planner.horizon=1) has one of the values; repeatable, all must hold")  # fmt: skip
    s.add_argument("--drop", action="append", nargs="+", default=[], metavar="FIELD=VALUE",
                   help="drop the records matching all of these conditions (as --where), e.g. "
                   "trials of a checkpoint since retrained: --drop 'model=DVF 8/256 single' "
                   "commit=2d9b6cb4c364; repeatable, each one drops its own matches")  # fmt: skip
    s.add_argument("--base-where", action="append", default=[], metavar="FIELD=VALUE[|VALUE]",
                   help="the same for the --paired base records")  # fmt: skip
    s.add_argument("--pair-across", action="append", default=[], choices=PAIR_FIELDS,
                   help="pair a trial with the base's of the same seeds whatever its scene "
                   "option (or its planner): e.g. --settle-after-push against the plain scene, "
                   "a planner against the expert (narrowed by --base-where)")  # fmt: skip
    s.add_argument("--stay-at", type=number_list(non_negative_float), metavar="GAIN[,GAIN...]",
                   help="add every trial replayed as its loop would have run with --min-gain "
                   "GAIN: the stay changes no plan, so the loop is the recorded one up to the "
                   "first push predicted to gain no more (plan-cost units); the archive keeps "
                   "the recorded trials only")  # fmt: skip


def add_sweep_parser(sub: argparse._SubParsersAction) -> None:
    """The options of ``sweep``: the sample counts and trials."""
    w = sub.add_parser(
        "sweep",
        help="one gather push per trial at several sample counts",
        description="The effect of the sample budget on one gather push (refine = samples/8).",
        formatter_class=HelpFormatter,
    )
    w.add_argument("--samples", required=True, help="comma-separated counts, e.g. 32,128,256")
    w.add_argument("--planners", type=comma_list(PLANNERS), default=("opt",), help="planners")
    w.add_argument("--trials", type=positive_int, default=4, help="trials (scenes)")
    w.add_argument("--split", choices=sorted(SPLITS), default="dev", help="scene seeds")
    w.add_argument("--iters", type=int, default=PlannerConfig.iters, help="Adam steps")
    w.add_argument("--checkpoint", help="model checkpoint (None: the shipped one)")
    w.add_argument("--out", required=True, help="folder of sweep.jsonl and the report")
    add_threads_argument(w, 1)


def add_prediction_parser(sub: argparse._SubParsersAction) -> None:
    """The options of ``prediction``: checkpoints to score, or the size sweep's models and training."""
    p = sub.add_parser(
        "prediction",
        help="single-step and sequential MSE on held-out episodes (paper Fig. 4a)",
        description="With --checkpoint: that model on the episodes it never trained on. "
        "Without: train each of --models on nested subsets of --sizes transitions for "
        "--steps Adam steps and compare (resumable through STEM.json).",
        formatter_class=HelpFormatter,
    )
    p.add_argument("--data", required=True, help="HDF5 transition dataset")
    p.add_argument("--checkpoint", nargs="+",
                   help="evaluate these checkpoints (no training), one row each; 'oc': the "
                   "analytic OC model; a particle model predicts from the recorded objects")  # fmt: skip
    p.add_argument("--all-rows", action="store_true",
                   help="with --checkpoint: every row of DATA (a file no model trained on)")  # fmt: skip
    p.add_argument("--crops", type=crop_pair, nargs="*", default=[],
                   help="with --checkpoint: also the sequential MSE of rollouts cropped SIZE:MARGIN")  # fmt: skip
    p.add_argument("--every", type=positive_int,
                   help="with --checkpoint: compare fields every EVERY recorded steps (default: each "
                   "model's stride; set it to compare models of different strides)")  # fmt: skip
    p.add_argument("--sizes", type=positive_int, nargs="+", default=[2000, 6000, 20000],
                   help="training-set sizes (transitions, whole episodes)")  # fmt: skip
    p.add_argument("--models", nargs="+", choices=MODELS, default=list(MODELS), help="models")
    p.add_argument("--steps", type=positive_int, default=600, help="Adam steps per model")
    p.add_argument("--patience", type=positive_int,
                   help="train each model to convergence instead: stop once this many epochs "
                   "bring no better loss on a tenth of its data held back")  # fmt: skip
    p.add_argument("--epochs", type=positive_int, default=300, help="with --patience: at most")
    p.add_argument("--augment", nargs="*", choices=MODELS, metavar="MODEL",
                   help="train these models with the 8 symmetries of the square (train.py "
                   "--augment); with no model named, every one")  # fmt: skip
    p.add_argument("--test-data",
                   help="without --checkpoint: score every model on every row of this file (one "
                   "no model trained on) in place of DATA's held-out episodes")  # fmt: skip
    p.add_argument("--stride", type=positive_int, default=1,
                   help="train every model to predict STRIDE recorded steps at once "
                   "(train.py --stride)")  # fmt: skip
    p.add_argument("--dvf-width", type=positive_int, default=8, help="DVF conv width")
    p.add_argument("--dvf-latent", type=positive_int, default=256, help="DVF bottleneck units")
    p.add_argument("--batch-size", type=positive_int, default=32, help="batch size")
    p.add_argument("--lr", type=float, default=2e-3, help="Adam learning rate")
    p.add_argument("--model-lr", nargs="+", type=model_rate, default=[], metavar="MODEL=LR",
                   help="a model's own learning rate in place of --lr")  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="split, subset and init seed")
    p.add_argument("--val-fraction", type=float, default=0.1, help="held-out episodes")
    p.add_argument("--out", required=True, help="report stem: writes STEM.md and STEM.json")
    p.add_argument("--runs", help="with --patience: the models' checkpoints, from which a rerun "
                   "continues a cut-off training (default: STEM_runs beside the report)")  # fmt: skip
    p.add_argument("--rollout-trials", type=positive_int,
                   help="with --patience: also plan with each trained model in closed loop, "
                   "trials 0..N-1 of the gather setting (the paper appendix's rollout loss), "
                   "into RUNS/MODEL@SIZE/rollout (resumable)")  # fmt: skip
    p.add_argument("--rollout-split", choices=sorted(SPLITS), default="test",
                   help="with --rollout-trials: the scene seeds")  # fmt: skip
    p.add_argument("--rollout-planner", choices=PLANNERS, default="rs",
                   help="with --rollout-trials: the planner, at its default budget")  # fmt: skip
    add_threads_argument(p, None)


def add_perception_parser(sub: argparse._SubParsersAction) -> None:
    """The options of ``perception``: the split and number of scenes."""
    c = sub.add_parser(
        "perception",
        help="the RGB-D camera's perceived field against the segmentation field",
        description="Settled random piles of a seed split seen by the simulated RGB-D camera: "
        "mean squared error, IoU and mass error of the perceived density field against the "
        "segmentation field, as calibrated and with each camera fault on its own "
        "(pose error, pixel noise, blur, lighting).",
        formatter_class=HelpFormatter,
    )
    c.add_argument("--split", choices=sorted(SPLITS), default="test",
                   help="scene seeds: dev for tuning, test for reported tables")  # fmt: skip
    c.add_argument("--scenes", type=positive_int, default=200,
                   help="scenes 0..SCENES-1 of the split (odd ones with an obstacle)")  # fmt: skip
    c.add_argument("--out", required=True, help="report stem: writes STEM.md and STEM.json")


def add_figures_parser(sub: argparse._SubParsersAction) -> None:
    """The options of ``figures``: the results folder whose figures are redrawn, or the
    paper's figures drawn from the shipped models."""
    f = sub.add_parser(
        "figures",
        help="redraw a results folder's figures from its reports' JSON, or draw the paper's",
        description="Redraw every figure the reports of a results folder link (success after "
        "each push, learning curves, correlation) from the reports' JSON, in the shared "
        "figure style; each report's .md and .json stay as they are. With --prediction, "
        "--optimisation, --toy, --rollouts or --paper, draw the paper's figures instead, "
        "from the shipped models and test-split scenes, into docs/figures/.",
        formatter_class=HelpFormatter,
    )
    f.add_argument("--results", default="docs/results", help="folder of STEM.{md,json} reports")
    f.add_argument("--prediction", metavar="DATA",
                   help="draw push-end predictions of the default model, the gated U-Net and "
                   "OC on pushes of this recording (paper Fig. 4b)")  # fmt: skip
    # the figures drawn instead of redrawing the reports' (each a flag of its own)
    for flag, text in (
        ("--optimisation", "draw the planner's draws refined over its Adam steps on test scenes "
         "(the paper's appendix figure of trajectory optimisation)"),
        ("--toy", "train a shallow FCN on the one-pixel-a-step pusher scene and draw its "
         "rollout (the paper's appendix toy example)"),
        ("--rollouts", "run closed-loop test episodes with straight and curved pushes and draw "
         "a strip of frames each (paper Fig. 6)"),
        ("--paper", "all four of the paper's figures (Fig. 4b from --prediction, default "
         "data/test.h5)"),
    ):  # fmt: skip
        f.add_argument(flag, action="store_true", help=text)
    f.add_argument(
        "--figure-out",
        help="the figure's path, with one figure drawn (None: docs/figures/NAME.png)",
    )
    f.add_argument("--seed", type=int, default=0, help="with --prediction: the pushes' choice")
    f.add_argument(
        "--trial",
        type=int,
        default=0,
        help="with --optimisation and --rollouts: the test-split trial (scene)",
    )
    f.add_argument(
        "--checkpoint", help="with --optimisation and --rollouts: the model (None: the shipped one)"
    )
    add_threads_argument(f, None)
