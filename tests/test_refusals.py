"""Every command refused on bad input exits 2 with one line on stderr and leaves the disk as it
was; a foreign file (a text file, another program's HDF5, zip or JSON) handed in as a
checkpoint, dataset, calibration or image is named in that line with what it is not."""

from __future__ import annotations

import json
import pickle
import zipfile
from pathlib import Path

import h5py
import pytest

ROOT = Path(__file__).resolve().parents[1]
CAMERA = ROOT / "docs" / "figures" / "camera_example.png"
CORNERS = ["--corners", "147", "87", "84", "446", "556", "446", "493", "87"]
SMALL = ["--samples", "4", "--refine", "1", "--iters", "0", "--pushes", "1"]


def _listing(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


@pytest.fixture
def foreign(tmp_path) -> dict[str, Path]:
    """Files of other programs: text, an HDF5 of someone else's, a plain pickle, a zip."""
    files = {"text": tmp_path / "notes.txt", "hdf5": tmp_path / "other.h5"}
    files["text"].write_text("meeting notes\n- push the pile left\n")
    with h5py.File(files["hdf5"], "w") as f:
        f["values"] = [1.0, 2.0, 3.0]
    files["pickle"] = tmp_path / "weights.pkl"
    files["pickle"].write_bytes(pickle.dumps({"w": [1.0, 2.0]}))
    files["zip"] = tmp_path / "bundle.zip"
    with zipfile.ZipFile(files["zip"], "w") as z:
        z.writestr("readme.txt", "not weights")
    files["json"] = tmp_path / "other.json"
    files["json"].write_text(json.dumps({"name": "not a calibration"}))
    return files


def _refused(capsys, main, argv: list[str], *needles: str) -> str:
    """``main(argv)`` exits 2 with one stderr line holding every needle; that line."""
    assert main(argv) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


# ---- nothing written on refusal, a command at a time ------------------------------------------


def test_plan_refused_writes_nothing(tmp_path, capsys):
    from nfd_taichi.cli import plan

    out = tmp_path / "o9"
    _refused(capsys, plan.main, [*SMALL, "--weight", "alpha1=nan", "--out", str(out)], "alpha1")
    _refused(capsys, plan.main, [*SMALL, "--weight", "alpha2=inf", "--out", str(out)], "finite")
    argv = [*SMALL, "--split", "dev", "--seed", "999", "--episodes", "2", "--out", str(out)]
    _refused(capsys, plan.main, argv, "trial 1000")  # the second episode lies past the split
    assert not out.exists()


def test_train_refused_writes_nothing(tmp_path, capsys, foreign):
    from nfd_taichi.cli import train

    out = tmp_path / "t1"
    data = str(ROOT / "tests" / "data" / "heldout_small.h5")
    _refused(capsys, train.main, ["--data", "not_a_dataset", "--out", str(out)], "not_a_dataset")
    _refused(capsys, train.main, ["--data", data, "--out", str(out), "--resume"], "last.pt")
    argv = ["--data", data, "--out", str(out), "--init", str(foreign["text"])]
    _refused(capsys, train.main, argv, "--init", "not a checkpoint")
    argv = ["--data", data, "--out", str(out), "--model", "dpi", "--unroll", "2"]
    _refused(capsys, train.main, argv, "particle model")
    argv = ["transporter", "--data", str(foreign["hdf5"]), "--out", str(tmp_path / "tp.pt")]
    _refused(capsys, train.main, argv, "expert dataset")
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in foreign.values())


def test_generate_refused_leaves_the_disk_as_it_was(tmp_path, capsys):
    from nfd_taichi.cli import generate

    text = tmp_path / "notes.h5"
    text.write_text("not a dataset\n")
    before = _listing(tmp_path)
    argv = ["--out", str(text), "--transitions", "5", "--resume", "--no-progress"]
    _refused(capsys, generate.main, argv, "notes.h5", "not a readable HDF5 file")
    assert _listing(tmp_path) == before  # not renamed to .partial, no lock left
    argv = ["--out", str(tmp_path / "d.h5"), "--transitions", "5", "--pile-spread", "-1"]
    _refused(capsys, generate.main, argv, "pile_spread")
    argv = ["expert", "--out", str(tmp_path / "e.h5"), "--pushes", "5", "--first-seed", "1000"]
    _refused(capsys, generate.main, argv, "overlap the 'dev' split")
    argv = ["--out", str(tmp_path / "d.h5"), "--transitions", "5", "--draw-physics",
            "--friction", "0.2"]  # fmt: skip
    _refused(capsys, generate.main, argv, "drop --friction")
    assert _listing(tmp_path) == before


def test_evaluate_rollout_and_sweep_refused_write_nothing(tmp_path, capsys, foreign):
    from nfd_taichi.cli import evaluate

    out = tmp_path / "r"
    base = ["rollout", "--settings", "gather", "--trials", "1", *SMALL, "--out", str(out)]
    _refused(capsys, evaluate.main, [*base, "--weight", "alpha1=nan"], "alpha1")
    argv = [*base, "--planners", "transporter", "--policy-checkpoint", str(foreign["text"])]
    _refused(capsys, evaluate.main, argv, "--policy-checkpoint", "notes.txt", "not a checkpoint")
    _refused(capsys, evaluate.main, [*base, "--checkpoint", str(foreign["zip"])], "bundle.zip")
    argv = ["sweep", "--samples", "4", "--trials", "1001", "--out", str(out)]
    _refused(capsys, evaluate.main, argv, "trial 1000")
    argv = ["sweep", "--samples", "4", "--checkpoint", str(foreign["text"]), "--out", str(out)]
    _refused(capsys, evaluate.main, argv, "not a checkpoint")
    assert not out.exists()


def test_evaluate_summarize_refused_writes_no_report(tmp_path, capsys, foreign):
    from nfd_taichi.cli import evaluate

    rec = {"key": "dev/gather/rs/x/trial0", "split": "dev", "setting": "gather", "trial": 0}
    rec.update(planner_name="rs", model="NFD", model_weights="0123abcd", scene_label="")
    for name, trial in (("a", 0), ("b", 7)):  # the base holds another trial only
        (tmp_path / name).mkdir()
        line = json.dumps({**rec, "key": f"dev/gather/rs/x/trial{trial}", "trial": trial})
        (tmp_path / name / "trials.jsonl").write_text(line + "\n")
    before = _listing(tmp_path)
    stem = str(tmp_path / "summary")
    argv = ["summarize", str(tmp_path / "a"), "--report", stem, "--paired", str(tmp_path / "b")]
    _refused(capsys, evaluate.main, argv, "--paired")
    argv = [
        "summarize",
        str(tmp_path / "a"),
        "--report",
        stem,
        "--policies",
        str(foreign["pickle"]),
    ]
    _refused(capsys, evaluate.main, argv, "weights.pkl", "not a checkpoint")
    assert _listing(tmp_path) == before


def test_evaluate_prediction_and_perception_refused_write_nothing(tmp_path, capsys, foreign):
    from nfd_taichi.cli import evaluate

    stem = tmp_path / "stem"
    data = str(ROOT / "tests" / "data" / "heldout_small.h5")
    argv = ["prediction", "--data", str(foreign["text"]), "--checkpoint", "oc", "--out", str(stem)]
    _refused(capsys, evaluate.main, argv, "notes.txt", "not an HDF5 file")
    argv = ["prediction", "--data", data, "--checkpoint", "oc", str(foreign["pickle"])]
    _refused(capsys, evaluate.main, [*argv, "--out", str(stem)], "weights.pkl")
    argv = ["prediction", "--data", data, "--rollout-trials", "2", "--out", str(stem)]
    _refused(capsys, evaluate.main, argv, "--patience")
    argv = ["perception", "--scenes", "1001", "--out", str(stem)]
    _refused(capsys, evaluate.main, argv, "trial 1000")
    assert not list(tmp_path.glob("stem*"))


def test_benchmark_refused_writes_nothing(tmp_path, capsys, foreign):
    from nfd_taichi.cli import benchmark

    stem = str(tmp_path / "bench")
    argv = ["--only", "models", "--baseline", str(foreign["text"]), "--out", stem]
    _refused(capsys, benchmark.main, argv, "--baseline", "notes.txt", "not a checkpoint")
    argv = ["--only", "kernels", "--policy-checkpoint", str(foreign["zip"]), "--out", stem]
    _refused(capsys, benchmark.main, argv, "--only models")
    assert not list(tmp_path.glob("bench*"))


def test_correlation_refused_generates_no_data(tmp_path, capsys, foreign):
    from nfd_taichi.cli import correlation

    out = tmp_path / "c"
    _refused(capsys, correlation.main, ["--max-distance", "-1", "--out", str(out)], "max_distance")
    _refused(capsys, correlation.main, ["--bins", "1", "--out", str(out)], "bins")
    argv = ["--checkpoint", str(foreign["text"]), "--out", str(out)]
    _refused(capsys, correlation.main, argv, "notes.txt", "not a checkpoint")
    assert not out.exists()


def test_calibrate_refused_writes_nothing(tmp_path, capsys):
    from nfd_taichi.cli import calibrate

    out = tmp_path / "calib.json"
    argv = [str(CAMERA), *CORNERS, "--out", str(out), "--preview", str(tmp_path / "p.xyz")]
    _refused(capsys, calibrate.main, argv, "p.xyz", ".xyz")
    argv = [str(CAMERA), *CORNERS[:-2], "9999", "87", "--out", str(out)]
    _refused(capsys, calibrate.main, argv)
    assert list(tmp_path.iterdir()) == []


# ---- foreign files: one line naming the file and what it is not --------------------------------


@pytest.mark.parametrize("kind", ["text", "pickle", "zip", "hdf5"])
def test_a_foreign_checkpoint_is_named_in_one_line(tmp_path, capsys, foreign, kind):
    from nfd_taichi.cli import plan

    path = foreign[kind]
    argv = [*SMALL, "--checkpoint", str(path), "--out", str(tmp_path / "o")]
    line = _refused(capsys, plan.main, argv, str(path), "is not a checkpoint")
    assert "weights_only" not in line and "torch.load" not in line
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    "kind,what", [("text", "not an HDF5 file"), ("hdf5", "not one generate_data.py wrote")]
)
def test_a_foreign_dataset_is_named_in_one_line(tmp_path, capsys, foreign, kind, what):
    from nfd_taichi.cli import train

    argv = ["--data", str(foreign[kind]), "--out", str(tmp_path / "t")]
    _refused(
        capsys, train.main, argv, str(foreign[kind]), "not a readable transition dataset", what
    )
    assert not (tmp_path / "t").exists()


@pytest.fixture
def calibration(tmp_path) -> Path:
    from nfd_taichi.cli import calibrate

    out = tmp_path / "calib.json"
    assert calibrate.main([str(CAMERA), *CORNERS, "--out", str(out)]) == 0
    return out


@pytest.mark.parametrize("kind,what", [("text", "not a JSON file"), ("json", "nfd-calibrate")])
def test_a_foreign_calibration_is_named_in_one_line(tmp_path, capsys, foreign, kind, what):
    from nfd_taichi.cli import plan

    argv = ["--observation", "image", "--image", str(CAMERA), "--calibration", str(foreign[kind])]
    argv += ["--goal", "0.58", "0.02", *SMALL, "--out", str(tmp_path / "p")]
    _refused(capsys, plan.main, argv, str(foreign[kind]), "is not a calibration", what)
    assert not (tmp_path / "p").exists()


@pytest.mark.parametrize("kind", ["text", "hdf5"])
def test_a_foreign_image_is_named_in_one_line(tmp_path, capsys, foreign, calibration, kind):
    from nfd_taichi.cli import calibrate, plan

    path = str(foreign[kind])
    argv = ["--observation", "image", "--image", path, "--calibration", str(calibration)]
    argv += ["--goal", "0.58", "0.02", *SMALL, "--out", str(tmp_path / "p")]
    _refused(capsys, plan.main, argv, path, "is not an image")
    argv = [path, *CORNERS, "--out", str(tmp_path / "c.json")]
    _refused(capsys, calibrate.main, argv, path, "is not an image")
    assert not (tmp_path / "p").exists() and not (tmp_path / "c.json").exists()
