"""Evaluations behind the result tables; each writes a generated report (markdown + JSON
headed by its command, commit, date, machine and seeds).

    nfd-evaluate rollout --settings gather --planners opt --out out/gather     # closed loop
    nfd-evaluate rollout --settings gather --planners opt --out out/gather --ray --address auto
    nfd-evaluate rollout --settings gather,gather+obstacle --planners oc-rs --out out/oc  # OC
    nfd-evaluate summarize out/gather out/obstacle --report docs/results/rollout
    nfd-evaluate sweep --samples 32,128,256 --trials 4 --split dev --out out/sweep
    nfd-evaluate prediction --data data/train.h5 --out docs/results/prediction
    nfd-evaluate perception --split test --scenes 200 --out docs/results/perception
    nfd-evaluate figures --results docs/results       # redraw the figures from the JSON
    nfd-evaluate figures --prediction data/test.h5    # push-end predictions (paper Fig. 4b)
    nfd-evaluate figures --paper                      # Fig. 4b, Fig. 6 and the appendix's two

Rollouts and sweeps resume: a rerun skips the trials already in OUT.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

from ..evaluation.rollout_config import SCENE_OPTIONS, WORKSPACE, RolloutConfig, rollout_scenes
from ..evaluation.seeds import describe
from ..planning.config import LEARNED_POLICIES
from ..sim.env import EnvConfig
from .common import (
    backend_from_args,
    check_checkpoint_file,
    entry_point,
    make_parser,
    parse_weights,
    planner_options,
    planning_model,
    set_threads,
    workspace_sides,
)
from .evaluate_args import (
    add_figures_parser,
    add_perception_parser,
    add_prediction_parser,
    add_rollout_parser,
    add_summarize_parser,
    add_sweep_parser,
    crop_pair,
    model_rate,
)


def build_parser() -> argparse.ArgumentParser:
    # the module docstring is the command's description; each subcommand's options are
    # evaluate_args'
    parser = make_parser(__doc__)
    sub = parser.add_subparsers(dest="mode", required=True, metavar="MODE")
    add_rollout_parser(sub)
    add_summarize_parser(sub)
    add_sweep_parser(sub)
    add_prediction_parser(sub)
    add_perception_parser(sub)
    add_figures_parser(sub)
    return parser


def _dispatch(args, command: str) -> int:
    handlers = {"rollout": _rollout, "summarize": _summarize, "sweep": _sweep,
                "prediction": _prediction, "perception": _perception,
                "figures": _figures}  # fmt: skip
    return handlers[args.mode](args, command)


def _rollout(args, command: str) -> int:
    from ..evaluation.rollout import for_model, run_rollouts

    base = EnvConfig()
    given = {k: getattr(args, k) for k in SCENE_OPTIONS if getattr(args, k) is not None}
    scene = {k: v for k, v in given.items() if v != getattr(base, k)}
    if args.workspace is not None:
        scene[WORKSPACE] = list(workspace_sides(args.workspace))
    scenes = rollout_scenes(scene, args.preset)
    if set(LEARNED_POLICIES) & {*args.planners, *args.other_planners} or args.init != "none":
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
    from ..evaluation.summary import paired_comparison, paired_on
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
    recorded = records
    if args.stay_at:
        from ..evaluation.optimism import stayed_at

        if args.worst_figures:
            raise ValueError("--worst-figures needs the final poses a --stay-at replay lacks")
        keys = {r["key"] for r in records}
        replays = [x for gain in args.stay_at for r in recorded
                   if (x := stayed_at(r, gain)) is not None and x["key"] not in keys]  # fmt: skip
        if not replays:
            raise ValueError(f"--stay-at {args.stay_at}: no trial here can be replayed so")
        records = recorded + replays
    base = None
    if args.paired:
        base = unique_records(
            [r for source in args.paired for r in records_of(source) if keep_base(r)]
        )[0]
    policies = None
    if args.policies:
        from ..policies.learned import policy_costs

        for path in args.policies:
            check_checkpoint_file(path, "--policies")
        policies = policy_costs(args.policies)
    rows = None
    if base is not None:  # refused before anything is written
        rows = paired_comparison(records, base, args.pair_across)
        if not rows:
            raise ValueError("--paired: no trial of the base folders matches these trials")
    write_rollout_report(args.report, records, command, worst_figures=args.worst_figures,
                         policies=policies)  # fmt: skip
    if args.archive:
        write_archive(args.archive, recorded)
    print(Path(args.report).with_suffix(".md").read_text())
    if rows is not None:
        stem = f"{args.report}_paired"
        body = paired_table(rows) + (
            "\nPer-trial difference in final success against the base folders' trial of the "
            f"same {paired_on(args.pair_across)} and number (and model, where the base "
            "holds several); ± is its standard error.\n"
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
    from ..evaluation.prediction import evaluate_checkpoint, prediction_model
    from ..evaluation.render import checkpoint_table, prediction_table
    from ..evaluation.size_sweep import prediction_sweep, sweep_runs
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


# where ``figures`` draws each of the paper's figures unless told
PAPER_FIGURES = {"prediction": "docs/figures/prediction_fields.png",
                 "optimisation": "docs/figures/trajectory_optimisation.png",
                 "toy": "docs/figures/toy_example.png",
                 "rollouts": "docs/figures/rollout_strips.png"}  # fmt: skip


def _figures(args, command: str) -> int:
    from ..evaluation.figures import redraw_figures

    if args.paper and args.prediction is None:
        args.prediction = "data/test.h5"
    asked = {"prediction": args.prediction is not None, "optimisation": args.optimisation,
             "toy": args.toy, "rollouts": args.rollouts}  # fmt: skip
    chosen = [name for name in PAPER_FIGURES if args.paper or asked[name]]
    if not chosen:
        written = redraw_figures(args.results, on_figure=lambda p: print(p, flush=True))
        print(f"{len(written)} figures redrawn in {args.results}")
        return 0
    if args.figure_out and len(chosen) > 1:
        raise ValueError(f"--figure-out names one figure; {len(chosen)} are asked for")
    if args.prediction is not None and not Path(args.prediction).is_file():
        raise ValueError(f"--prediction {args.prediction}: no such file")
    set_threads(args.threads)
    model = None
    if {"optimisation", "rollouts"} & set(chosen):
        from ..models import load_model

        if args.checkpoint is not None:
            check_checkpoint_file(args.checkpoint)
        model = load_model(args.checkpoint)
    for name in chosen:
        out = args.figure_out or PAPER_FIGURES[name]
        if name == "prediction":
            from ..evaluation.prediction_figure import save_prediction_fields

            save_prediction_fields(args.prediction, out, seed=args.seed)
        elif name == "optimisation":
            from ..evaluation.optimisation_figure import (
                optimisation_traces,
                save_optimisation_figure,
            )

            save_optimisation_figure(optimisation_traces(model, trial=args.trial), model.grid, out)
        elif name == "toy":
            from ..analysis.toy import save_toy_figure, train_toy_fcn

            result = train_toy_fcn()
            print(f"toy example: held-out one-step MSE {result.one_step_mse:.2e} (nothing "
                  f"moves {result.unchanged_mse:.2e}), rollout {result.rollout_mse:.2e}")  # fmt: skip
            save_toy_figure(result, out)
        else:
            from ..evaluation.rollout_strips import save_rollout_strips, strip_episodes

            save_rollout_strips(strip_episodes(model, trial=args.trial), model.grid, out)
        print(out, flush=True)
    return 0


main = entry_point(build_parser, _dispatch, "evaluate.py")

__all__ = ["build_parser", "crop_pair", "main", "model_rate", "trial_line"]

if __name__ == "__main__":
    sys.exit(main())
