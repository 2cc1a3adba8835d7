"""The README's results block is the one generated from the committed reports' JSON; a
selected record that is missing or ambiguous fails loudly; the command's exit statuses."""

import json
import re
import shutil
from pathlib import Path

import pytest

from nfd_taichi.cli.readme_results import END, START, build_parser, main, splice
from nfd_taichi.evaluation.headline import LINK, MAX_LINE, RESULTS, build
from nfd_taichi.evaluation.headline_tables import DIFFUSION_TAGS, NFD, POLICY_TAGS, TABLES

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
NAMES = sorted({r.report for t in TABLES for r in t.rows})
LINKED_ROW = re.compile(r"^\| .* \| \[report\]\(docs/results/(\w+)\.md\) \|$")


def _block(text: str) -> list[str]:
    lines = text.splitlines()
    return lines[lines.index(START) + 1 : lines.index(END)]


@pytest.fixture(scope="module")
def block() -> str:
    return build()


@pytest.fixture
def results(tmp_path) -> Path:
    """A copy of the reports the tables read, to break."""
    folder = tmp_path / "results"
    folder.mkdir()
    for name in NAMES:
        for suffix in (".json", ".md"):
            shutil.copy(RESULTS / f"{name}{suffix}", folder)
    return folder


def _edit(folder: Path, name: str, change) -> None:
    path = folder / f"{name}.json"
    report = json.loads(path.read_text())
    change(report)
    path.write_text(json.dumps(report))


def test_the_readme_block_is_the_generated_one(block):
    text = README.read_text()
    assert splice(text, block) == text, "stale: run `python scripts/readme_results.py`"


def test_the_readme_fits_150_lines_none_over_the_line_limit():
    lines = README.read_text().splitlines()
    assert len(lines) <= 150
    assert max(len(line) for line in lines) <= MAX_LINE


def test_every_results_line_is_short_and_every_row_ends_in_its_report_link():
    lines = _block(README.read_text())
    assert max(len(line) for line in lines) <= MAX_LINE
    linked = [m for m in map(LINKED_ROW.search, lines) if m]
    assert len(linked) == sum(len(t.rows) for t in TABLES)
    assert all((ROOT / LINK / f"{m[1]}.md").is_file() for m in linked)


def test_the_policy_tags_the_rows_select_are_the_shipped_policies():
    policies = json.loads((RESULTS / "transporter.json").read_text())["policies"]
    assert {Path(p["path"]).name: p["tag"] for p in policies} == POLICY_TAGS


def test_the_diffusion_tags_the_rows_select_are_the_shipped_policies():
    from nfd_taichi.models.checkpoint import CHECKPOINT_DIR
    from nfd_taichi.policies.learned import file_tag

    policies = json.loads((RESULTS / "diffusion_policy.json").read_text())["policies"]
    named = {Path(p["path"]).name: p["tag"] for p in policies if p["policy"] == "diffusion"}
    assert named == DIFFUSION_TAGS
    assert {name: file_tag(CHECKPOINT_DIR / name) for name in named} == DIFFUSION_TAGS


def test_a_missing_record_names_the_report_and_the_selector(results):
    def drop_nfd_rs(report):
        nfd_rs = {"setting": "gather", "model": NFD, "planner": "rs"}
        report["rows"] = [r for r in report["rows"] if {k: r[k] for k in nfd_rs} != nfd_rs]

    _edit(results, "rollout_baselines", drop_nfd_rs)
    selector = f"setting='gather', model='{NFD}', planner='rs'"
    with pytest.raises(
        ValueError, match=f"rollout_baselines: no record with {re.escape(selector)}"
    ):
        build(results)


def test_an_ambiguous_selector_fails_as_loudly(results):
    def twice(report: dict) -> None:
        (row,) = [r for r in report["rows"] if r["scene"] == "friction=1" and r["planner"] == "curve"]
        report["rows"].append(row)

    _edit(results, "generalization_transport", twice)
    with pytest.raises(
        ValueError, match=r"generalization_transport: 2 records with .*scene='friction=1'"
    ):
        build(results)


def test_a_ratio_cell_divides_the_row_by_the_record_it_names(results):
    def gated_at_half(report: dict) -> None:
        rows = report["results"]["planner"]["rows"]
        pick = {"budget": "paper", "planner": "opt"}
        (default, gated) = (
            next(r for r in rows if r["implementation"] == name and pick.items() <= r.items())
            for name in ("default", "gated")
        )
        gated["median_s"] = default["median_s"] / 2

    _edit(results, "planner_speed", gated_at_half)
    row = "| NFD-Opt a push, default model |"
    (line,) = [x for x in build(results).splitlines() if x.startswith(row)]
    assert "| 2.00× the time |" in line and "the U-Net, same run: 2.2 s" in line


def test_a_missing_report_is_named(results):
    (results / "compute.json").unlink()
    with pytest.raises(ValueError, match=r"compute\.json does not exist"):
        build(results)


def test_the_command_rewrites_only_the_block_and_checks_it(tmp_path, results, capsys):
    readme = tmp_path / "README.md"
    fresh = "A line of the prose around the block.\n" + README.read_text()
    stale = fresh.replace(_block(fresh)[3], "| gather | NFD-RS | 0.000 ± 0.000 | … |")
    readme.write_text(stale)
    args = ["--readme", str(readme), "--results", str(results)]

    assert main([*args, "--check"]) == 1
    err = capsys.readouterr().err
    line = fresh.splitlines().index(_block(fresh)[3]) + 1
    assert f"README.md:{line}: the results block is stale" in err and "0.000 ± 0.000" in err
    assert readme.read_text() == stale  # --check writes nothing

    assert main(args) == 0
    assert readme.read_text() == fresh
    assert main([*args, "--check"]) == 0


def test_bad_input_exits_2_with_one_line(tmp_path, results, capsys):
    readme = tmp_path / "README.md"
    readme.write_text(README.read_text().replace(END, ""))
    assert main(["--readme", str(readme), "--results", str(results), "--check"]) == 2
    assert "results end" in capsys.readouterr().err

    readme.write_text(README.read_text())
    (results / "transporter.json").unlink()
    assert main(["--readme", str(readme), "--results", str(results)]) == 2
    err = capsys.readouterr().err
    assert "transporter.json does not exist" in err and len(err.strip().splitlines()) == 1
    assert readme.read_text() == README.read_text()  # nothing written

    assert main(["--readme", str(tmp_path / "absent.md"), "--results", str(results)]) == 2


def test_the_command_is_an_entry_point_with_help_on_every_option():
    assert (
        'nfd-readme-results = "nfd_taichi.cli.readme_results:main"'
        in (ROOT / "pyproject.toml").read_text()
    )
    assert all(a.help for a in build_parser()._actions)
