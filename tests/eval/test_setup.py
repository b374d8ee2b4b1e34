"""glad-train eval's set-up errors: one line saying what to install (without the libero extra) or what to set (a
renderer that cannot start); the one headless cv2 the Makefile's install leaves."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from click.testing import CliRunner

from glad_train.cli import main


def test_without_libero_eval_says_what_to_install(tmp_path, monkeypatch):
    for name in [m for m in sys.modules if m == "libero" or m.startswith("libero.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "libero", None)  # import libero raises ImportError
    run = CliRunner().invoke(main, ["eval", "--export", str(tmp_path), "--out", str(tmp_path / "eval")])
    errors = [line for line in run.output.splitlines() if line.startswith("Error")]
    assert run.exit_code == 2 and len(errors) == 1
    assert "glad-train eval needs LIBERO" in errors[0] and "pip install 'glad-featcache[libero]'" in errors[0]
    assert not (tmp_path / "eval").exists()


def test_a_renderer_that_cannot_start_says_what_to_set(tiny_export, tmp_path):
    pytest.importorskip("libero.libero", reason="LIBERO is the libero extra (make test installs it)")
    run = subprocess.run([sys.executable, "-m", "glad_train", "eval", "--export", str(tiny_export), "--out",
                          str(tmp_path / "eval")], env=os.environ | {"MUJOCO_GL": "no-such-backend"},
                         capture_output=True, text=True, timeout=300)  # fmt: skip
    errors = [line for line in run.stderr.splitlines() if line.startswith("Error")]
    assert run.returncode == 2 and len(errors) == 1, run.stderr
    assert "MUJOCO_GL=no-such-backend" in errors[0] and "set MUJOCO_GL=egl" in errors[0]


def test_one_headless_cv2():
    pytest.importorskip("libero.libero", reason="the clash comes with the libero extra")
    import importlib.metadata

    import cv2

    installed = {d.metadata["Name"].lower() for d in importlib.metadata.distributions()}
    assert "opencv-python-headless" in installed and "opencv-python" not in installed
    assert importlib.metadata.version("opencv-python-headless").startswith(cv2.__version__)
