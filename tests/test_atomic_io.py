"""Crash-safe writes: a writer that fails half-way leaves the previous file whole and no temp
file behind (checkpoints, results JSON, reports), and a torn JSONL line is ignored and
repaired."""

from __future__ import annotations

import json

import pytest
import torch

from nfd_taichi.atomic_io import atomic_write, atomic_write_json
from nfd_taichi.evaluation.store import append_record, read_records
from nfd_taichi.models.checkpoint import read_checkpoint, save_atomic
from nfd_taichi.models.nfd import ModelConfig, NFDModel
from nfd_taichi.reports import write_report


class Crash(Exception):
    pass


def test_atomic_write_keeps_the_old_file_when_the_writer_raises_half_way(tmp_path):
    target = tmp_path / "result.txt"
    target.write_text("old content\n")

    def half_then_raise(path: str) -> None:
        with open(path, "w") as f:
            f.write("new con")
        raise Crash

    with pytest.raises(Crash):
        atomic_write(target, half_then_raise)
    assert target.read_text() == "old content\n"
    assert [p.name for p in tmp_path.iterdir()] == ["result.txt"]  # the temp file is gone
    fresh = tmp_path / "sub" / "new.txt"
    with pytest.raises(Crash):
        atomic_write(fresh, half_then_raise)
    assert not fresh.exists() and list(fresh.parent.iterdir()) == []


def test_results_json_survives_a_full_disk(tmp_path, disk_full):
    target = tmp_path / "results.json"
    atomic_write_json(target, {"rows": [1, 2, 3]})
    before = target.read_bytes()
    with pytest.raises(OSError), disk_full(4096):
        atomic_write_json(target, {"rows": list(range(10_000))})  # ~70 kB
    assert target.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["results.json"]


def test_report_survives_a_full_disk(tmp_path, disk_full):
    prov = {
        "command": "python scripts/x.py",
        "commit": "abc",
        "date": "2000-01-01 00:00 UTC",
        "seeds": None,
        "machine": {
            "cpus": 2,
            "torch_threads": 1,
            "taichi_arch": "cpu",
            "taichi_threads": 2,
            "device": "cpu",
            "platform": "linux",
            "torch": "2",
        },
    }
    md, js = write_report(tmp_path / "r", "Title", "old body\n", {"rows": [1]}, prov)
    old_md, old_js = md.read_text(), js.read_text()
    # the JSON is written first: it fails, and neither file changes
    with pytest.raises(OSError), disk_full(4096):
        write_report(tmp_path / "r", "Title", "body\n", {"rows": list(range(10_000))}, prov)
    assert (md.read_text(), js.read_text()) == (old_md, old_js)
    # the markdown fails: it keeps its old text, and the JSON is whole
    with pytest.raises(OSError), disk_full(4096):
        write_report(tmp_path / "r", "Title", "x" * 20_000, {"rows": [2]}, prov)
    assert md.read_text() == old_md
    assert json.loads(js.read_text())["rows"] in ([1], [2])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.json", "r.md"]


def _model(seed: int) -> NFDModel:
    torch.manual_seed(seed)
    return NFDModel(config=ModelConfig(channels=(4, 8, 8)))


def test_checkpoint_survives_a_full_disk(tmp_path, disk_full):
    path = tmp_path / "model.pt"
    old = _model(0)
    old.save(path)
    new = _model(1)
    with pytest.raises((OSError, RuntimeError)), disk_full(8192):
        new.save(path)  # ~30 kB of weights
    loaded = NFDModel.load(path)
    for a, b in zip(loaded.state_dict().values(), old.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b, atol=0, rtol=0)
    assert [p.name for p in tmp_path.iterdir()] == ["model.pt"]


def test_save_atomic_keeps_the_old_checkpoint_when_torch_save_raises_half_way(
    tmp_path, monkeypatch
):
    path = tmp_path / "last.pt"
    save_atomic({"epoch": 1, "w": torch.ones(1000)}, path)
    real_save = torch.save

    def torn_save(obj, f, *args, **kwargs):
        real_save(obj, f, *args, **kwargs)
        with open(f, "r+b") as fh:  # keep only the first half, as a killed write would
            fh.truncate(fh.seek(0, 2) // 2)
        raise Crash

    monkeypatch.setattr(torch, "save", torn_save)
    with pytest.raises(Crash):
        save_atomic({"epoch": 2, "w": torch.zeros(1000)}, path)
    assert read_checkpoint(path)["epoch"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["last.pt"]


def test_jsonl_torn_last_line_is_ignored_and_repaired_by_the_next_append(tmp_path, disk_full):
    path = tmp_path / "trials.jsonl"
    first = [{"key": "a", "values": [1.0, 2.0]}, {"key": "b", "values": [3.0]}]
    for r in first:
        append_record(path, r)
    size = path.stat().st_size
    with pytest.raises(OSError), disk_full(size + 10):
        append_record(path, {"key": "c", "values": list(range(100))})
    text = path.read_text()
    assert len(text) == size + 10 and not text.endswith("\n")  # a torn line was left
    assert read_records(path) == first
    append_record(path, {"key": "d"})
    assert read_records(path) == [*first, {"key": "d"}]
    lines = path.read_text().splitlines()
    assert lines[-1] == '{"key": "d"}' and len(lines) == 4  # the torn fragment is its own line
    assert read_records(tmp_path / "missing.jsonl") == []
