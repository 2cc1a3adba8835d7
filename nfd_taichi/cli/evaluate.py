"""Evaluations behind the result tables; each writes a generated report (markdown + JSON
headed by its command, commit, date, machine and seeds).

    nfd-evaluate rollout --settings gather --planners opt --out out/gather     # closed loop
    nfd-evaluate rollout --settings gather --planners opt --out out/gather --ray --address auto
    nfd-evaluate rollout --settings gather,gather+obstacle --planners oc-rs --out out/oc  # OC
    nfd-evaluate summarize out/gather out/obstacle --report docs/results/rollout
    nfd-evaluate sweep --samples 32,128,256 --trials 4 --split dev --out out/sweep
    nfd-evaluate prediction --data data/train.h5 --out docs/results/prediction
    nfd-evaluate perception --split test --scenes 200 --out docs/results/perception

Rollouts and sweeps resume: a rerun skips the trials already in OUT.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

from ..evaluation.rollout import PRESETS, SCENE_OPTIONS, SETTINGS, WORKSPACE, RolloutConfig
from ..evaluation.seeds import SPLITS, describe
from ..models import MODELS
from ..planning import ALL_PLANNERS, PLANNERS, PlannerConfig
from ..sim.env import DEFAULT_SIZES, OBSERVATIONS, EnvConfig
from .common import (
    HelpFormatter,
    add_backend_arguments,
    add_device_argument,
    add_planner_arguments,
    add_threads_argument,
    add_weight_argument,
    add_workspace_argument,
    backend_from_args,
    check_checkpoint_file,
    comma_list,
    entry_point,
    make_parser,
    parse_weights,
    planner_options,
    planning_model,
    positive_int,
    set_threads,
    workspace_sides,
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


def build_parser() -> argparse.ArgumentParser:
    parser = make_parser(__doc__)
    sub = parser.add_subparsers(dest="mode", required=True, metavar="MODE")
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
    g.add_argument("--pusher-length", type=float, default=e.pusher_length,
                   help="blade length, m (the model renders the same blade)")  # fmt: skip
    g.add_argument("--mass", type=float, default=e.mass, help="object mass, kg")
    g.add_argument("--friction", type=float, default=e.friction, help="lateral friction")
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
    return parser


def _dispatch(args, command: str) -> int:
    handlers = {"rollout": _rollout, "summarize": _summarize, "sweep": _sweep,
                "prediction": _prediction, "perception": _perception}  # fmt: skip
    return handlers[args.mode](args, command)


def _rollout(args, command: str) -> int:
    from ..evaluation.rollout import for_model, run_rollouts

    base = EnvConfig()
    given = {k: getattr(args, k) for k in SCENE_OPTIONS if getattr(args, k) is not None}
    scene = {k: v for k, v in given.items() if v != getattr(base, k)}
    if args.workspace is not None:
        scene[WORKSPACE] = list(workspace_sides(args.workspace))
    scenes = list(PRESETS[args.preset].values()) if args.preset else [scene]
    if args.preset and scene:
        raise ValueError(f"--preset {args.preset} sets the scene; drop {sorted(scene)}")
    if "transporter" in (*args.planners, *args.other_planners) or args.init != "none":
        check_checkpoint_file(args.policy_checkpoint, "--policy-checkpoint")
    configs = [
        RolloutConfig(
            settings=args.settings,
            planners=args.planners,
            other_planners=args.other_planners,
            split=args.split,
            trials=args.trials,
            first_trial=args.first_trial,
            pushes=args.pushes,
            keep_going=args.keep_going,
            weights=parse_weights(args.weight),
            planner=planner_options(args),
            scene=sc,
        )
        for sc in scenes
    ]  # every configuration is checked before anything runs
    from tqdm import tqdm

    # none asked for: every trial in this process, in one env; --threads is each task's
    asked = args.ray or args.workers or args.address
    if asked and args.device != "cpu":
        raise ValueError("--device is for trials in this process: drop --workers/--ray/--address")
    backend = backend_from_args(args, args.threads) if asked else None
    set_threads(args.threads)
    model = planning_model(args.checkpoint, args.device)
    try:
        # each workspace at the model's resolution, checked before any trial runs
        configs = [for_model(config, model) for config in configs]
        for config in configs:
            run_rollouts(config, model, args.out, command,
                         on_trial=lambda r: tqdm.write(trial_line(r)), backend=backend,
                         progress=True)  # fmt: skip
    finally:
        if backend is not None:
            backend.shutdown()
    print((Path(args.out) / "report.md").read_text())
    return 0


def trial_line(rec: dict) -> str:
    """One progress line for a finished trial."""
    last = rec["pushes"][-1]
    median = statistics.median(p["planning_time"] for p in rec["pushes"])
    return (
        f"{rec['key']}: normalized cost {last['normalized_cost']:.4f} success "
        f"{last['success']:.3f} median plan {median:.2f} s"
    )


def _summarize(args, command: str) -> int:
    from ..evaluation.render import paired_table
    from ..evaluation.report import seeds_of, write_rollout_report
    from ..evaluation.store import record_filter, records_of, unique_records, write_archive
    from ..evaluation.summary import paired_comparison
    from ..reports import provenance, write_report

    keep, keep_base = record_filter(args.where), record_filter(args.base_where)
    drops = [record_filter(group) for group in args.drop]
    records, repeats = unique_records(
        [r for source in args.dirs for r in records_of(source)
         if keep(r) and not any(drop(r) for drop in drops)]
    )  # fmt: skip
    if not records:
        raise ValueError(f"no trial records in {args.dirs} match {args.where}")
    if repeats:
        print(f"{repeats} trial records found in more than one source, counted once",
              file=sys.stderr)  # fmt: skip
    base = None
    if args.paired:
        base = unique_records(
            [r for source in args.paired for r in records_of(source) if keep_base(r)]
        )[0]
    policies = None
    if args.policies:
        from ..policies.transporter import policy_costs

        for path in args.policies:
            check_checkpoint_file(path, "--policies")
        policies = policy_costs(args.policies)
    rows = None
    if base is not None:  # refused before anything is written
        rows = paired_comparison(records, base)
        if not rows:
            raise ValueError("--paired: no trial of the base folders matches these trials")
    write_rollout_report(args.report, records, command, worst_figures=args.worst_figures,
                         policies=policies)  # fmt: skip
    if args.archive:
        write_archive(args.archive, records)
    print(Path(args.report).with_suffix(".md").read_text())
    if rows is not None:
        stem = f"{args.report}_paired"
        body = paired_table(rows) + (
            "\nPer-trial difference in final success against the base folders' trial of the "
            "same split, setting, scene, planner and number (and model, where the base holds "
            "several); ± is its standard error.\n"
        )
        write_report(stem, "Paired comparison", body, {"rows": rows},
                     provenance(command, seeds_of(records)))  # fmt: skip
        print(body)
    return 0


def _sweep(args, command: str) -> int:
    from ..evaluation.sweep import run_sample_sweep

    try:
        counts = [int(c) for c in args.samples.split(",") if c]
    except ValueError as e:
        raise ValueError(f"--samples {args.samples!r}: expected integers like 32,128") from e
    set_threads(args.threads)
    model = planning_model(args.checkpoint)

    def show(r: dict) -> None:
        print(f"{r['key']}: normalized cost {r['normalized_cost']:.4f}", flush=True)

    run_sample_sweep(model, counts, list(args.planners), args.trials, args.split, args.iters,
                     args.out, command, on_record=show)  # fmt: skip
    print((Path(args.out) / "report.md").read_text())
    return 0


def _prediction(args, command: str) -> int:
    import json

    from ..data.dataset import TransitionDataset
    from ..evaluation.prediction import (
        evaluate_checkpoint,
        prediction_model,
        prediction_sweep,
        sweep_runs,
    )
    from ..evaluation.render import checkpoint_table, prediction_table
    from ..reports import provenance, write_report
    from ..training.loop import TrainConfig

    if args.test_data and args.checkpoint:
        raise ValueError(
            "--test-data scores the sweep; with --checkpoint use --data FILE --all-rows"
        )
    for path in args.checkpoint or []:
        if path != "oc":
            check_checkpoint_file(path)
    set_threads(args.threads)
    ds = TransitionDataset(args.data)
    stem = Path(args.out)
    prov = provenance(command, {"description": f"held-out episodes of {args.data}"})
    if args.checkpoint:
        if args.all_rows:
            prov["seeds"]["description"] = f"every row of {args.data}"
        models = {path: prediction_model(path, ds) for path in args.checkpoint}  # all load first
        results = {}
        for path, model in models.items():
            results[path] = evaluate_checkpoint(model, ds, args.val_fraction, args.seed,
                                                args.all_rows, args.crops, args.every)  # fmt: skip
            print(json.dumps({path: results[path]}, indent=1), flush=True)
        body = checkpoint_table(results, args.crops)
        names = ", ".join(args.checkpoint)
        write_report(stem, f"Prediction accuracy of {names}", body, results, prov)
        print(body)
        return 0
    converge = args.patience is not None
    planning = None
    if args.rollout_trials:
        if not converge:
            raise ValueError(
                "--rollout-trials plans the models trained to convergence: add --patience"
            )
        planning = RolloutConfig(settings=("gather",), planners=(args.rollout_planner,),
                                 split=args.rollout_split, trials=args.rollout_trials)  # fmt: skip
    train = TrainConfig(epochs=args.epochs if converge else 10**6, batch_size=args.batch_size,
                        lr=args.lr, seed=args.seed, max_steps=None if converge else args.steps,
                        val_fraction=args.val_fraction, patience=args.patience,
                        stride=args.stride)  # fmt: skip
    dvf = {"width": args.dvf_width, "latent": args.dvf_latent}
    archs = {"dvf": dvf, "dvf_improved": dvf}
    augmented = None if args.augment is None else (args.augment or list(args.models))
    test = TransitionDataset(args.test_data) if args.test_data else None
    if test is not None:
        prov["seeds"]["description"] = f"every row of {args.test_data}"
    result = prediction_sweep(ds, args.sizes, args.models, train, stem.with_suffix(".json"),
                              architectures=archs, runs=args.runs, lrs=dict(args.model_lr),
                              augmented=augmented, test=test)  # fmt: skip
    title = "Prediction accuracy: NFD vs DVF"
    if planning is not None:
        from ..evaluation.rollout import rollout_checkpoints
        from ..evaluation.summary import PAPER_SIZES

        runs = sweep_runs(stem.with_suffix(".json"), args.runs)
        result["rollout"] = planning.to_dict()
        prov["seeds"]["description"] += (
            "; rollouts: " + describe(planning.split, 0, planning.trials)["description"]
        )
        keys = [f"{m}@{n}" for n in args.sizes for m in args.models]

        def keep(key: str, row: dict) -> None:  # the report after each model's rollouts
            # the paper's number for this row is its appendix's loss at this size (RS only)
            model, size = key.split("@")
            loss = PAPER_SIZES.get((model, int(size)), (None, None))[1]
            row["paper_cost"] = loss if planning.planners == ("rs",) else None
            row["paper_success"] = None
            result["results"][key]["rollout"] = row
            write_report(stem, title, prediction_table(result["results"], args.sizes,
                                                       args.models), result, prov)  # fmt: skip
            print(
                f"{key} rollout: cost {row['mean_normalized_cost']:.4f} success "
                f"{row['mean_success']:.3f} over {row['trials']} trials",
                flush=True,
            )

        rollout_checkpoints({k: runs / k for k in keys}, planning, command, on_row=keep)
    body = prediction_table(result["results"], args.sizes, args.models)
    write_report(stem, title, body, result, prov)
    print(body)
    return 0


def _perception(args, command: str) -> int:
    from ..evaluation.perception import evaluate_perception, write_perception_report

    def show(k: int, errors: dict) -> None:
        e = errors["rgbd/none"]
        print(f"scene {k}: MSE {e['mse']:.2e} IoU(>0.5) {e['iou_half']:.3f} mass error "
              f"{e['mass_error']:+.3f}", flush=True)  # fmt: skip

    result = evaluate_perception(args.split, args.scenes, on_scene=show)
    write_perception_report(args.out, result, args.split, command)
    print(Path(args.out).with_suffix(".md").read_text())
    return 0


main = entry_point(build_parser, _dispatch, "evaluate.py")

if __name__ == "__main__":
    sys.exit(main())
