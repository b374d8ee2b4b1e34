"""What a run reports: JSON lines always, TensorBoard on request (an extra), the loss curve with matplotlib (an
extra, skipped with one warning without it), and log lines in featcache's one format."""

from __future__ import annotations

import json
import logging
import sys

import pytest
from click.testing import CliRunner

from glad_train import pretrain
from glad_train.cli import main
from glad_train.errors import ConfigError
from glad_train.train import plot_loss_curve
from tests.train.conftest import tiny_config

RECORDS = [{"step": s, "split": "train", "loss": 2.0 / s, "action_ce": 1.5 / s, "distill": 0.5 / s} for s in (1, 2, 3)]
RECORDS += [{"step": 3, "split": "val", "loss": 0.9}]


def test_the_loss_curve_is_a_matplotlib_png(tmp_path):
    pytest.importorskip("matplotlib")
    path = plot_loss_curve(RECORDS, tmp_path / "curve.png")
    assert path == tmp_path / "curve.png" and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_without_matplotlib_the_curve_is_skipped_with_one_warning(tmp_path, monkeypatch, caplog):
    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)  # what an absent package imports as
    with caplog.at_level(logging.WARNING, logger="glad_train"):
        assert plot_loss_curve(RECORDS, tmp_path / "curve.png") is None
    assert [r.getMessage() for r in caplog.records] == [
        "curve.png not drawn: matplotlib is not installed (pip install 'glad-featcache[plot]')"]
    assert not (tmp_path / "curve.png").exists()


def test_tensorboard_without_its_package_is_refused_before_training(train_store, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)
    with pytest.raises(ConfigError, match=r"tensorboard package: pip install 'glad-featcache\[tensorboard\]'"):
        pretrain(tiny_config(train_store, tmp_path, report_to="tensorboard"))
    assert not tmp_path.joinpath("metrics.jsonl").exists()


def test_tensorboard_gets_every_record_and_a_resume_replaces_what_followed_the_checkpoint(train_store, tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    common = dict(steps=3, batch_size=2, val_episodes=1, report_to="tensorboard")
    pretrain(tiny_config(train_store, tmp_path, checkpoint_every=1, **common))
    result = pretrain(tiny_config(train_store, tmp_path, resume=str(tmp_path / "checkpoints" / "step_00000001"),
                                  **common))
    events = EventAccumulator(str(tmp_path / "tensorboard"))
    events.Reload()
    assert [e.step for e in events.Scalars("train/distill")] == [1, 2, 3]
    assert [e.value for e in events.Scalars("train/distill")][1:] == pytest.approx(
        [r["distill"] for r in result.history])
    assert [e.step for e in events.Scalars("val/loss")] == [3]


@pytest.fixture
def restored_logging():
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    yield
    root.handlers[:], root.level = handlers, level


def test_cli_logs_json_lines_in_featcaches_format(train_store, tmp_path, restored_logging, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)  # a warning to log
    result = CliRunner().invoke(main, ["--log-format", "json", "pretrain", "--cache", str(train_store), "--out",
                                       str(tmp_path), "--steps", "2", "--batch-size", "2", "--no-progress"])
    assert result.exit_code == 0, result.output
    printed = json.loads(result.stdout)  # stdout: the result alone, its final metrics included
    assert printed["steps"] == 2 and printed["train"]["step"] == 2 and {"loss", "distill"} <= printed["train"].keys()
    ours = [json.loads(line) for line in result.stderr.splitlines() if '"logger": "glad_train"' in line]
    assert [(r["level"], r["message"].split()[0]) for r in ours] == [
        ("INFO", "pretrain:"), ("INFO", "store:"),  # the start-up stages, as they begin
        ("WARNING", "the"),  # the store's features are of a random-weight teacher
        ("WARNING", "store"),  # of its two cameras, the run took the first
        ("INFO", "dataset:"), ("INFO", "training"),  # what it trains on
        ("INFO", "model:"), ("INFO", "step"), ("INFO", "step"), ("INFO", "step"),
        ("WARNING", "loss_curve.png")]
    assert "made with random weights" in ours[2]["message"] and "teacher vggt-tiny" in ours[5]["message"]
    assert ours[2]["message"].startswith("the features array of store ")  # which array it means
    assert "bins" in ours[5]["message"]
    assert ours[9]["message"].startswith("step 2: loss ")
    assert "WARNING:glad_train" not in result.stderr
