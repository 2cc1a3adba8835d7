"""Command lines: help for every command and mode, help text and defaults on every option,
bad input → status 2 with nothing written, the package's public imports."""

import argparse
import importlib
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
COMMANDS = ("plan", "evaluate", "train", "generate", "correlation", "benchmark", "calibrate")


def _parsers(parser: argparse.ArgumentParser):
    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                yield from _parsers(sub)


@pytest.mark.parametrize("name", COMMANDS)
def test_every_option_has_help_and_shows_its_default(name):
    module = importlib.import_module(f"nfd_taichi.cli.{name}")
    for parser in _parsers(module.build_parser()):
        assert isinstance(parser.formatter_class, type)
        assert issubclass(parser.formatter_class, argparse.ArgumentDefaultsHelpFormatter)
        for action in parser._actions:
            if isinstance(action, (argparse._HelpAction, argparse._SubParsersAction)):
                continue
            assert action.help, f"{name}: {action.option_strings or action.dest} has no help"


@pytest.mark.parametrize(
    "script,args",
    [
        ("plan.py", []),
        ("evaluate.py", []),
        ("evaluate.py", ["rollout"]),
        ("evaluate.py", ["summarize"]),
        ("evaluate.py", ["sweep"]),
        ("evaluate.py", ["prediction"]),
        ("evaluate.py", ["perception"]),
        ("evaluate.py", ["figures"]),
        ("train.py", []),
        ("generate_data.py", []),
        ("correlation.py", []),
        ("benchmark.py", []),
        ("calibrate.py", []),
    ],
)
def test_help_exits_0(script, args):
    done = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / script), *args, "--help"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    assert "usage:" in done.stdout
    if script != "evaluate.py" or args:  # the mode list itself has no options
        assert "(default:" in done.stdout


def test_evaluate_needs_a_mode_and_rejects_unknown_ones():
    from nfd_taichi.cli.evaluate import main

    for argv in ([], ["--rollout"], ["nope"]):
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 2


def test_rollout_bad_input_exits_2_and_writes_nothing(tmp_path, capsys):
    from nfd_taichi.cli.evaluate import main

    out = tmp_path / "r"
    assert main(["rollout", "--out", str(out), "--trials", "2", "--first-trial", "2"]) == 2
    assert "first_trial" in capsys.readouterr().err
    assert main(["rollout", "--out", str(out), "--weight", "alpha9=1"]) == 2
    assert "alpha9" in capsys.readouterr().err
    assert main(["rollout", "--out", str(out), "--trials", "1001"]) == 2  # beyond the split
    assert not out.exists()
    assert main(["summarize", str(tmp_path / "empty"), "--report", str(tmp_path / "s")]) == 2
    assert "no trial records" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_train_and_generate_bad_input_exit_2(tmp_path, capsys):
    from nfd_taichi.cli import generate, train

    assert train.main(["--data", str(tmp_path / "none.h5"), "--out", str(tmp_path / "o")]) == 2
    assert "not a readable transition dataset" in capsys.readouterr().err
    existing = tmp_path / "d.h5"
    existing.write_bytes(b"")
    assert generate.main(["--out", str(existing), "--transitions", "5"]) == 2
    assert "exists" in capsys.readouterr().err


def test_entry_points_are_declared_for_every_command():
    text = (ROOT / "pyproject.toml").read_text()
    for cmd, module in [
        ("nfd-plan", "plan"),
        ("nfd-evaluate", "evaluate"),
        ("nfd-train", "train"),
        ("nfd-generate", "generate"),
        ("nfd-correlation", "correlation"),
        ("nfd-benchmark", "benchmark"),
        ("nfd-calibrate", "calibrate"),
    ]:
        assert f'{cmd} = "nfd_taichi.cli.{module}:main"' in text
        assert callable(importlib.import_module(f"nfd_taichi.cli.{module}").main)


def test_public_imports_and_default_grid():
    from nfd_taichi import Grid, gather_cost, spread_cost
    from nfd_taichi.sim import EnvConfig, PileEnv

    assert EnvConfig().grid == Grid() and callable(PileEnv)
    s = torch.rand(2, 64, 64, dtype=torch.float64)
    goal = Grid().box_mask((0.6, 0.1), (0.06, 0.06))
    torch.testing.assert_close(gather_cost(s, goal), gather_cost(s, goal, Grid()))
    torch.testing.assert_close(spread_cost(s), spread_cost(s, Grid()))
    assert not torch.equal(gather_cost(s, goal), gather_cost(s, goal, alpha2=0.0))


def test_plan_split_replays_the_evaluation_trial(tmp_path):
    """plan.py --split dev --seed K plans exactly what trial K of a dev rollout planned."""
    import json

    from nfd_taichi.cli import evaluate, plan

    small = ["--samples", "4", "--refine", "1", "--iters", "1", "--pushes", "1"]
    small += ["--num-objects", "6", "--short-points", "0"]
    assert plan.main([*small, "--split", "dev", "--seed", "1", "--out", str(tmp_path / "p")]) == 0
    (episode,) = json.loads((tmp_path / "p" / "episodes.json").read_text())["episodes"]
    argv = ["rollout", "--split", "dev", "--trials", "2", "--first-trial", "1", "--settings"]
    argv += ["gather", "--planners", "opt", *small, "--out", str(tmp_path / "r")]
    assert evaluate.main(argv) == 0
    (trial,) = [json.loads(line) for line in (tmp_path / "r" / "trials.jsonl").open()]
    assert episode["seed"] == trial["seed"] == 1001
    assert episode["pushes"][0]["waypoints"] == trial["pushes"][0]["waypoints"]
