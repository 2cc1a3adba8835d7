"""Generated reports and seed splits."""

import json

import pytest

from nfd_taichi.evaluation import seeds
from nfd_taichi.reports import markdown_table, provenance, write_report


def test_report_has_its_header_and_json(tmp_path):
    prov = provenance("python scripts/x.py --a 1", seeds.describe("test", 0, 20))
    md, js = write_report(tmp_path / "r", "A title", "body text\n", {"rows": [1, 2]}, prov)
    text = md.read_text()
    assert text.startswith("# A title\n")
    assert "- command: `python scripts/x.py --a 1`" in text
    assert "- commit: `" in text and "UTC" in text
    assert f"{prov['machine']['cpus']} CPUs" in text and "torch threads" in text
    assert "test split, trials 0-19 (scene seeds 2000-2019" in text
    assert text.endswith("body text\n")
    doc = json.loads(js.read_text())
    assert doc["rows"] == [1, 2] and doc["provenance"]["command"] == prov["command"]
    assert doc["provenance"]["seeds"]["scene_seeds"] == [2000, 2019]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.json", "r.md"]  # no temp files


def test_markdown_table():
    assert markdown_table(["a", "b"], [[1, "x"]]) == "| a | b |\n|---|---|\n| 1 | x |\n"


def test_seed_splits_never_overlap():
    dev = {seeds.scene_seed("dev", k) for k in range(seeds.SPLIT_SIZE)}
    test = {seeds.scene_seed("test", k) for k in range(seeds.SPLIT_SIZE)}
    assert len(dev) == len(test) == seeds.SPLIT_SIZE and not dev & test
    assert seeds.scene_seed("dev", 0) == 1000 and seeds.scene_seed("test", 0) == 2000
    with pytest.raises(ValueError, match="outside"):
        seeds.scene_seed("test", seeds.SPLIT_SIZE)
    with pytest.raises(ValueError, match="unknown seed split"):
        seeds.scene_seed("train", 0)
