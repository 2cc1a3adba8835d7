import json

import pytest

from nfd_taichi.cli.train import main
from nfd_taichi.training.curves import read_curve


def _run(folder, vals, epochs=300, patience=3, unrolled=False):
    folder.mkdir()
    key = "val_unrolled_mse" if unrolled else "val_mse"
    history = [
        {"epoch": i + 1, "train_loss": 2 * v, "seconds": 10.0, key: v, "val_mse": v}
        for i, v in enumerate(vals)
    ]
    (folder / "history.json").write_text(json.dumps(history))
    config = {"model_name": "dvf", "train": {"epochs": epochs, "patience": patience}}
    (folder / "config.json").write_text(json.dumps(config))
    return folder


def test_a_curve_reads_its_stopping_rule_and_tail_change(tmp_path):
    # 12 epochs; best before the last 10 is 8.0 (epoch 2), best overall 6.0 (epoch 9)
    vals = [10.0, 8.0, 9.0, 9.0, 7.5, 7.0, 6.5, 6.2, 6.0, 6.1, 6.3, 6.05]
    c = read_curve(_run(tmp_path / "a", vals, patience=3))
    assert (c.best_epoch, c.best, c.seconds) == (9, 6.0, 120.0)
    assert c.tail_change() == pytest.approx(6.0 / 8.0 - 1.0)  # -25 %
    assert c.status == "early-stopped"  # three epochs after the best brought nothing better
    assert read_curve(_run(tmp_path / "b", vals, patience=4)).status == "unfinished"
    assert read_curve(_run(tmp_path / "c", vals, epochs=12, patience=None)).status == "all epochs"
    assert read_curve(_run(tmp_path / "d", vals[:5])).tail_change() is None


def test_an_unrolled_run_is_scored_by_what_it_minimises(tmp_path):
    c = read_curve(_run(tmp_path / "u", [3.0, 2.0], unrolled=True))
    assert c.score == "val_unrolled_mse"


def test_a_policy_record_is_read_from_the_json_beside_its_checkpoint(tmp_path):
    history = [
        {"epoch": e, "train_loss": 5.0 - e, "val_loss": v, "seconds": 60.0 * (e + 1)}
        for e, v in enumerate([4.0, 3.0, 3.5])
    ]
    record = {"train": {"epochs": 60, "patience": 1}, "history": history}
    (tmp_path / "policy.json").write_text(json.dumps(record))
    c = read_curve(tmp_path / "policy.pt")
    assert c.epochs == [1, 2, 3] and c.best_epoch == 2 and c.status == "early-stopped"
    assert c.seconds == 180.0  # the policy's seconds are cumulative


def test_a_policy_checkpoint_without_its_json_gives_the_curve_it_holds(tmp_path):
    from nfd_taichi.policies.transporter import TransporterConfig, TransporterNet, save_policy

    history = [
        {"epoch": e, "train_loss": 5.0 - e, "val_loss": v, "seconds": 60.0 * (e + 1)}
        for e, v in enumerate([4.0, 3.0, 3.5, 3.2])
    ]
    config = TransporterConfig(rotations=2, crop=3, width=2, features=2)
    record = {"train": {"epochs": 60, "patience": 6}, "history": history}
    save_policy(tmp_path / "shipped.pt", config, TransporterNet(config).state_dict(), record)
    c = read_curve(tmp_path / "shipped.pt")
    assert c.name == "shipped" and c.epochs == [1, 2, 3, 4] and c.best_epoch == 2
    assert c.status == "unfinished" and c.seconds == 240.0


def test_the_curves_command_rejects_what_is_not_a_run(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["curves", str(tmp_path / "empty"), "--report", str(tmp_path / "r")]) == 2
    assert "no history.json" in capsys.readouterr().err
    assert main(["curves", str(tmp_path / "nothing.pt"), "--report", str(tmp_path / "r")]) == 2
    assert not (tmp_path / "r.md").exists()


def test_a_policy_curve_keeps_the_epoch_its_record_kept(tmp_path):
    # the run counts an improvement only beyond its threshold: a later epoch lower by 1e-9
    # is not a new best, so patience ran out from the epoch it kept
    vals = [4.0, 3.0, 3.0 - 1e-9, 3.5]
    history = [{"epoch": e, "train_loss": 5.0, "val_loss": v, "seconds": 60.0 * (e + 1)}
               for e, v in enumerate(vals)]  # fmt: skip
    record = {"train": {"epochs": 60, "patience": 2}, "history": history, "best_epoch": 1}
    (tmp_path / "policy.json").write_text(json.dumps(record))
    c = read_curve(tmp_path / "policy.pt")
    assert c.best_epoch == 2 and c.best == 3.0 and c.status == "early-stopped"
    del record["best_epoch"]  # without it, the least score
    (tmp_path / "policy.json").write_text(json.dumps(record))
    assert read_curve(tmp_path / "policy.pt").status == "unfinished"
