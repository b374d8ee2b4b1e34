"""What an evaluation reports: Wilson intervals, per-task and per-suite rates, the average over suites; --suite."""

from __future__ import annotations

import pytest

from glad_train.eval.errors import EvalConfigError
from glad_train.eval.results import summarise, table, wilson
from glad_train.eval.suites import SUITES, resolve_suites


def test_wilson_intervals():
    assert wilson(0, 1) == pytest.approx((0.0, 0.79345), abs=1e-5)
    assert wilson(475, 500) == pytest.approx((0.92723, 0.96591), abs=1e-5)  # by hand: centre 0.94657, half 0.01934
    assert wilson(10, 10)[1] == pytest.approx(1.0) and wilson(0, 0) == (0.0, 1.0)


def test_rates_per_task_and_suite_and_their_average():
    episodes = [{"suite": suite, "task": task, "trial": trial, "instruction": f"task {task}", "success": ok}
                for suite, task, trial, ok in [("libero_goal", 0, 0, True), ("libero_goal", 0, 1, False),
                                               ("libero_goal", 1, 0, True), ("libero_10", 0, 0, False)]]  # fmt: skip
    summary = summarise(episodes)
    goal = summary["suites"]["libero_goal"]
    assert (goal["successes"], goal["episodes"]) == (2, 3) and goal["tasks"]["0"]["rate"] == 0.5
    assert summary["average"] == pytest.approx((2 / 3 + 0) / 2)
    assert "average over suites" in table(summary) and "  1 task 1" in table(summary)


def test_suites_and_their_step_limits():
    assert [s.name for s in resolve_suites(["libero_goal,libero_goal_swap", "libero_goal"])] == ["libero_goal",
                                                                                                  "libero_goal_swap"]
    assert SUITES["libero_10_object"].max_steps == 550 and SUITES["libero_10_object"].base == "libero_10"
    assert len([s for s in SUITES.values() if s.perturbation]) == 16
    with pytest.raises(EvalConfigError, match="libero_100: not a suite"):
        resolve_suites("libero_100")
