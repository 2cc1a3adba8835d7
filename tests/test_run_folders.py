"""Run folders with one writer: two evaluations started on one folder record each trial once
(the second is refused, naming the first), a store holding a trial twice is refused, a
record torn by a kill is cut off and its trial run again, and a checkpoint replaced under a
run is neither read into it nor resumed into its folder."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from nfd_taichi.evaluation.store import LOCK_NAME, read_records, write_archive
from nfd_taichi.locking import InUse, hold_lock

ROOT = Path(__file__).resolve().parents[1]
TRIALS = 12
ARGV = ["rollout", "--split", "dev", "--trials", str(TRIALS), "--settings", "gather"]
ARGV += ["--planners", "rs", "--pushes", "2", "--num-objects", "6", "--samples", "4"]
ARGV += ["--refine", "1", "--iters", "0", "--short-points", "0", "--threads", "1"]


def _keys(folder: Path) -> list[str]:
    return [json.loads(line)["key"] for line in (folder / "trials.jsonl").open()]


def _start(out: Path) -> subprocess.Popen:
    env = {**os.environ, "TI_SKIP_VERSION_CHECK": "ON"}
    cmd = [sys.executable, str(ROOT / "scripts" / "evaluate.py"), *ARGV, "--out", str(out)]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


@pytest.fixture(scope="module")
def shared_run(tmp_path_factory) -> tuple[Path, list[tuple[int, str]]]:
    """Two evaluations of one configuration into one folder, the second started while the
    first runs its trials: the folder, and each process's exit status and stderr."""
    out = tmp_path_factory.mktemp("shared") / "run"
    first = _start(out)
    deadline = time.time() + 300
    while not (out / "config.json").exists():  # written once the run has started
        assert first.poll() is None, first.communicate()[1]
        assert time.time() < deadline, "the first evaluation never started its trials"
        time.sleep(0.05)
    second = _start(out)
    done = [(p.wait(timeout=600), p.communicate()[1]) for p in (first, second)]
    return out, done


def test_two_evaluations_on_one_folder_record_each_trial_once(shared_run):
    out, ((code1, err1), (code2, err2)) = shared_run
    assert code1 == 0, err1
    keys = _keys(out)
    assert len(keys) == len(set(keys)) == TRIALS  # every trial, each once
    assert sorted(r["trial"] for r in read_records(out / "trials.jsonl")) == list(range(TRIALS))
    # the second found the folder held: refused before writing, naming the holder
    assert code2 == 2, err2
    (line,) = err2.strip().splitlines()[-1:]
    assert "in use by pid" in line and socket.gethostname() in line and "rollout" in line
    assert not (out / LOCK_NAME).exists()  # released with the run


def test_a_held_folder_is_refused_and_left_as_it_was(shared_run, tmp_path, capsys):
    from nfd_taichi.cli import evaluate

    out = tmp_path / "run"
    shutil.copytree(shared_run[0], out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    with hold_lock(out / LOCK_NAME, "test"):
        assert evaluate.main([*ARGV, "--trials", str(TRIALS + 1), "--out", str(out)]) == 2
        assert f"in use by pid {os.getpid()} on host {socket.gethostname()}" in (
            capsys.readouterr().err
        )
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_a_store_holding_a_trial_twice_is_refused(shared_run, tmp_path, capsys):
    from nfd_taichi.cli import evaluate

    out = tmp_path / "run"
    shutil.copytree(shared_run[0], out)
    lines = (out / "trials.jsonl").read_text().splitlines(keepends=True)
    (out / "trials.jsonl").write_text("".join([*lines, lines[3]]))  # trial 3 recorded twice
    argv = ["summarize", str(out), "--report", str(tmp_path / "summary")]
    assert evaluate.main(argv) == 2
    err = capsys.readouterr().err
    assert "2 records of trial dev/gather" in err and "trial3" in err and "[4, 13]" in err
    assert not list(tmp_path.glob("summary*"))
    # an archive merges sources, whose trials may share keys (two models): not refused
    records = read_records(shared_run[0] / "trials.jsonl")
    other = [{**r, "model_weights": "0" * 8} for r in records]
    write_archive(tmp_path / "merged.jsonl.gz", records + other)
    assert evaluate.main(["summarize", str(tmp_path / "merged.jsonl.gz"), *argv[2:]]) == 0
    rows = json.loads((tmp_path / "summary.json").read_text())["rows"]
    assert sorted(r["trials"] for r in rows) == [TRIALS, TRIALS]
    before = (out / "trials.jsonl").read_bytes()
    assert evaluate.main([*ARGV, "--out", str(out)]) == 2  # resuming it is refused too
    assert "2 records of trial" in capsys.readouterr().err
    assert (out / "trials.jsonl").read_bytes() == before


def test_a_record_torn_by_a_kill_is_cut_off_and_its_trial_run_again(shared_run, tmp_path):
    from nfd_taichi.cli import evaluate

    out = tmp_path / "run"
    shutil.copytree(shared_run[0], out)
    store = out / "trials.jsonl"
    lines = store.read_text().splitlines(keepends=True)
    torn = json.loads(lines[-1])
    # a kill between the writes of one long record leaves its first part, no newline
    store.write_text("".join(lines[:-1]) + lines[-1][: len(lines[-1]) // 2])
    assert len(read_records(store)) == TRIALS - 1
    assert evaluate.main([*ARGV, "--out", str(out)]) == 0
    text = store.read_text()
    assert text.endswith("\n") and text.startswith("".join(lines[:-1]))
    records = [json.loads(line) for line in text.splitlines()]  # every line a whole record
    assert [r["key"] for r in records] == _keys(shared_run[0])  # the torn trial, once, last
    again = records[-1]
    assert again["key"] == torn["key"]
    # the same trial, replanned from its seeds
    assert again["pushes"][-1]["waypoints"] == torn["pushes"][-1]["waypoints"]


def test_a_dataset_being_written_is_refused_to_a_second_run(tmp_path):
    from nfd_taichi.data.generate import generate_dataset

    out = tmp_path / "d.h5"
    with hold_lock(f"{out}.lock", "test"), pytest.raises(InUse, match=f"pid {os.getpid()}"):
        generate_dataset(str(out), 5, resume=True, progress=False)
    assert list(tmp_path.iterdir()) == []


def test_a_held_training_or_sweep_folder_is_refused(tmp_path, capsys):
    from nfd_taichi.cli import evaluate, train

    out = tmp_path / "run"
    out.mkdir()
    data = str(ROOT / "tests" / "data" / "heldout_small.h5")
    with hold_lock(out / LOCK_NAME, "test"):
        assert train.main(["--data", data, "--out", str(out), "--no-progress"]) == 2
        assert f"run folder {out} is in use by pid {os.getpid()}" in capsys.readouterr().err
        argv = ["sweep", "--samples", "4", "--trials", "1", "--out", str(out)]
        assert evaluate.main(argv) == 2
        assert f"run folder {out} is in use by pid {os.getpid()}" in capsys.readouterr().err
        assert [p.name for p in out.iterdir()] == [LOCK_NAME]
    assert list(out.iterdir()) == []  # the lock file goes with its holder


def test_only_a_torn_last_line_is_cut(tmp_path):
    from nfd_taichi.evaluation.store import cut_torn_tail

    path = tmp_path / "s.jsonl"
    for text, kept in [('{"a": 1}\n{"b": 2', '{"a": 1}\n'), ('{"a"', ""), ('{"a": 1}\n', None)]:
        path.write_text(text)
        assert cut_torn_tail(path) == len(text) - len(kept if kept is not None else text)
        assert path.read_text() == (text if kept is None else kept)
    long = "x" * 200_000  # a line longer than the block read back at a time
    path.write_text(f"{long}\n{long}")
    assert cut_torn_tail(path) == len(long) and path.read_text() == f"{long}\n"
    assert cut_torn_tail(tmp_path / "missing.jsonl") == 0


def test_a_checkpoint_replaced_under_a_run_is_not_mixed_into_it(tmp_path, monkeypatch, capsys):
    """The model is read once, before the first trial: a checkpoint file replaced while the
    run goes on changes none of its trials; resuming the folder with the replaced file (other
    weights, the same trial keys) is refused, as it would skip the trials already there."""
    import torch

    from nfd_taichi.cli import evaluate
    from nfd_taichi.models import load_model
    from nfd_taichi.models.checkpoint import weights_tag

    first, other = tmp_path / "first.pt", tmp_path / "other.pt"
    model = load_model()
    model.save(first)
    with torch.no_grad():
        next(model.parameters()).mul_(1.01)  # another training of the same architecture
    model.save(other)
    tags = weights_tag(load_model(first)), weights_tag(load_model(other))
    assert tags[0] != tags[1]
    checkpoint = tmp_path / "model.pt"
    shutil.copyfile(first, checkpoint)
    trial_line = evaluate.trial_line

    def replace_after_first_trial(record: dict) -> str:
        os.replace(shutil.copyfile(other, tmp_path / "next.pt"), checkpoint)
        return trial_line(record)

    monkeypatch.setattr(evaluate, "trial_line", replace_after_first_trial)
    out = tmp_path / "run"

    def argv(trials: int, folder: Path = out) -> list[str]:
        return [
            *ARGV,
            "--trials",
            str(trials),
            "--checkpoint",
            str(checkpoint),
            "--out",
            str(folder),
        ]

    assert evaluate.main(argv(3)) == 0
    records = read_records(out / "trials.jsonl")
    assert [r["trial"] for r in records] == [0, 1, 2]
    assert {r["model_weights"] for r in records} == {tags[0]}  # every trial the first weights
    # resumed with the replaced file: refused in one line naming both weights, nothing written
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    capsys.readouterr()
    assert evaluate.main(argv(4)) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert f"planned with weights {tags[0]}, not this model's {tags[1]}" in line, line
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    # the other weights run in a folder of their own; the first weights resume this one
    assert evaluate.main(argv(1, tmp_path / "other")) == 0
    assert read_records(tmp_path / "other" / "trials.jsonl")[0]["model_weights"] == tags[1]
    shutil.copyfile(first, checkpoint)
    assert evaluate.main(argv(4)) == 0
    assert [r["trial"] for r in read_records(out / "trials.jsonl")] == [0, 1, 2, 3]
