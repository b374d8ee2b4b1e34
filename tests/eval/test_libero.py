"""glad-train eval in LIBERO's own simulator (the libero extra), with the tiny post-trained export: one task, one or
two trials, a few policy steps each. The files, resume and refusal, videos, an honest failure; success through
LIBERO's own goal check; a LIBERO-PRO suite; N = 2 workers equal to N = 1; a killed worker."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

pytest.importorskip("libero.libero", reason="LIBERO is the libero extra (make test installs it)")
pytestmark = pytest.mark.slow  # each test builds LIBERO environments (10-50 s each)

from glad_train.cli import main  # noqa: E402
from glad_train.eval.env import LiberoEnv  # noqa: E402
from glad_train.eval.errors import EvalError  # noqa: E402
from glad_train.eval.run import EvalOptions, evaluate  # noqa: E402


def options(export: Path, out: Path, **overrides) -> EvalOptions:
    defaults = dict(export=str(export), suites=("libero_spatial",), tasks=[0], trials=1, max_steps=2,
                    num_steps_wait=1, device="cpu", out=str(out), progress=False)  # fmt: skip
    return EvalOptions(**(defaults | overrides))


def episodes(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]


def test_eval_writes_its_files_resumes_and_refuses_another_protocol(tiny_export, tmp_path):
    import av

    out = tmp_path / "eval"
    args = ["eval", "--export", str(tiny_export), "--suite", "libero_spatial", "--tasks", "0", "--trials", "1",
            "--max-steps", "2", "--num-steps-wait", "1", "--device", "cpu", "--video", "all", "--out", str(out),
            "--no-progress"]  # fmt: skip
    run = CliRunner().invoke(main, args)
    assert run.exit_code == 0, run.output
    assert "libero_spatial" in run.output and "average over suites" in run.output
    (episode,) = episodes(out)
    assert episode["success"] is False and episode["steps"] == 2  # the untrained policy fails, and says so
    assert {"suite", "task", "trial", "init_state", "instruction", "seconds", "seed", "export"} <= set(episode)
    results = json.loads((out / "results.json").read_text())
    suite = results["suites"]["libero_spatial"]
    assert (suite["successes"], suite["episodes"], suite["rate"]) == (0, 1, 0.0)
    assert suite["wilson95"][0] == 0.0 and 0.75 < suite["wilson95"][1] < 0.8
    assert results["packages"]["robosuite"] == "1.4.0" and results["packages"]["mujoco"] == "3.3.0"
    assert (out / "results.png").stat().st_size > 0
    video = out / "videos" / "libero_spatial" / "task00_trial00_failure.mp4"
    with av.open(str(video)) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(frames) == 2 and frames[0].shape == (224, 224, 3)

    again = CliRunner().invoke(main, args)
    assert again.exit_code == 0, again.output
    assert json.loads(again.output.splitlines()[-1])["ran"] == 0 and len(episodes(out)) == 1  # resumed: kept

    other = CliRunner().invoke(main, [*args, "--seed", "8"])
    errors = [line for line in other.output.splitlines() if line.startswith("Error")]
    assert other.exit_code == 2 and len(errors) == 1 and "holds episodes of seed 7" in errors[0]


class GoalReachedEnv(LiberoEnv):
    """libero_spatial task 0 with its bowl put 3 cm above the plate after the init state (the notes' measured
    recipe): LIBERO's goal check then reports success within a few steps."""

    def begin(self, trial: int, seed: int, wait: int) -> np.ndarray:
        super().begin(trial, seed, wait)
        inner = self.env.env
        obs = inner._get_observations(force_update=True)
        joint = "akita_black_bowl_1_joint0"
        qpos = np.array(inner.sim.data.get_joint_qpos(joint))
        qpos[:3] = obs["plate_1_pos"] + np.array([0.0, 0.0, 0.03])
        inner.sim.data.set_joint_qpos(joint, qpos)
        inner.sim.forward()
        return self.frame(inner._get_observations(force_update=True))


def test_success_is_recorded_through_libero_s_goal_check(tiny_export, tmp_path):
    out = tmp_path / "eval"
    result = evaluate(options(tiny_export, out, max_steps=6, num_steps_wait=0), env_class=GoalReachedEnv)
    (episode,) = episodes(out)
    assert episode["success"] is True and 1 <= episode["steps"] <= 6
    assert result.results["suites"]["libero_spatial"]["rate"] == 1.0


def test_a_libero_pro_suite_builds_and_steps(tiny_export, tmp_path):
    out = tmp_path / "eval"
    result = evaluate(options(tiny_export, out, suites=("libero_goal_swap",), max_steps=1, num_steps_wait=0))
    (episode,) = episodes(out)
    assert episode["suite"] == "libero_goal_swap" and episode["steps"] == 1 and "error" not in episode
    assert result.results["statistics_keys"] == {"libero_goal_swap": "libero_spatial"}  # the file's only key


def _recorder(actions: dict):
    def observe(step) -> None:
        for index, spec in step.episodes.items():
            actions.setdefault(spec.key, []).append(step.actions[index])

    return observe


def _comparable(out: Path) -> list[dict]:
    return sorted(({k: v for k, v in e.items() if k != "seconds"} for e in episodes(out)),
                  key=lambda e: e["trial"])  # fmt: skip


def test_two_workers_give_the_episodes_actions_and_results_of_one(tiny_export, tmp_path):
    runs = {}
    for workers in (1, 2):
        actions: dict = {}
        result = evaluate(options(tiny_export, tmp_path / f"n{workers}", trials=2, workers=workers),
                          observer=_recorder(actions))  # fmt: skip
        runs[workers] = actions, result, _comparable(tmp_path / f"n{workers}")
    (actions_1, result_1, episodes_1), (actions_2, result_2, episodes_2) = runs[1], runs[2]
    assert episodes_1 == episodes_2 and len(episodes_1) == 2
    assert actions_1.keys() == actions_2.keys()
    for key in actions_1:
        np.testing.assert_allclose(np.stack(actions_1[key]), np.stack(actions_2[key]), atol=1e-5)
    assert result_1.results["suites"] == result_2.results["suites"]


def test_a_killed_worker_is_reported_and_its_episode_reruns_on_resume(tiny_export, tmp_path):
    out = tmp_path / "eval"
    killed = []

    def kill_worker_1(step) -> None:
        if 1 in step.episodes and not killed:
            killed.append(step.episodes[1].key)
            os.kill(step.workers.processes[1].pid, signal.SIGKILL)

    with pytest.raises(EvalError, match=r"1 episode\(s\) did not finish .*environment worker 1 .* died"):
        evaluate(options(tiny_export, out, trials=2, workers=2), observer=kill_worker_1)
    assert [e["trial"] for e in episodes(out)] == [0] and killed == [("libero_spatial", 0, 1)]
    result = evaluate(options(tiny_export, out, trials=2, workers=1))
    assert (result.kept, result.ran) == (1, 1) and sorted(e["trial"] for e in episodes(out)) == [0, 1]


def test_episodes_on_a_dask_cluster_are_those_of_a_local_run(tiny_export, tmp_path):
    """--scheduler: each episode a task on a dask worker with its own policy copy; the same seeds, steps and
    outcome as the lockstep loop here."""
    from distributed import LocalCluster

    evaluate(options(tiny_export, tmp_path / "local"))
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        result = evaluate(options(tiny_export, tmp_path / "cluster", scheduler=cluster.scheduler_address))
    assert _comparable(tmp_path / "cluster") == _comparable(tmp_path / "local") and result.ran == 1
