"""What an evaluation reports from its episodes: success counts and rates per task and per suite with 95 % Wilson
intervals, the average over suites (GLaD's and UniVLA's headline number), a terminal table and a bar chart."""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

__all__ = ["summarise", "table", "plot_results", "wilson"]

log = logging.getLogger("glad_train")
Z95 = 1.959963984540054  # the normal quantile of a two-sided 95 % interval


def wilson(successes: int, episodes: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a success rate (sound at 0 % and 100 %, unlike the normal approximation)."""
    if episodes == 0:
        return 0.0, 1.0
    rate = successes / episodes
    centre = (rate + z * z / (2 * episodes)) / (1 + z * z / episodes)
    half = z / (1 + z * z / episodes) * math.sqrt(rate * (1 - rate) / episodes + z * z / (4 * episodes * episodes))
    return max(0.0, centre - half), min(1.0, centre + half)


def _rates(successes: int, episodes: int) -> dict[str, Any]:
    low, high = wilson(successes, episodes)
    return {"successes": successes, "episodes": episodes, "rate": successes / episodes if episodes else None,
            "wilson95": [low, high]}  # fmt: skip


def summarise(episodes: Iterable[dict[str, Any]]) -> dict[str, Any]:
    """Per suite (in first-seen order) and per task within it; ``average``: the mean of the suites' rates."""
    suites: dict[str, dict[int, list[dict[str, Any]]]] = {}
    for episode in episodes:
        suites.setdefault(episode["suite"], {}).setdefault(episode["task"], []).append(episode)
    out: dict[str, Any] = {}
    for suite, tasks in suites.items():
        per_task = {}
        for task, runs in sorted(tasks.items()):
            per_task[str(task)] = _rates(sum(r["success"] for r in runs), len(runs)) | {
                "instruction": runs[0]["instruction"]}
        total = [r for runs in tasks.values() for r in runs]
        out[suite] = _rates(sum(r["success"] for r in total), len(total)) | {"tasks": per_task}
    rates = [s["rate"] for s in out.values() if s["rate"] is not None]
    return {"suites": out, "average": sum(rates) / len(rates) if rates else None}


def table(summary: dict[str, Any]) -> str:
    """The terminal table: one line per suite, its tasks indented under it, then the average."""
    lines = [f"{'suite / task':<44} {'success':>9} {'rate':>7}  95 % Wilson"]

    def row(name: str, entry: dict[str, Any]) -> str:
        low, high = entry["wilson95"]
        return (f"{name:<44.44} {entry['successes']:>4}/{entry['episodes']:<4} {100 * entry['rate']:>6.1f}%  "
                f"[{100 * low:.1f}, {100 * high:.1f}]")  # fmt: skip

    for suite, entry in summary["suites"].items():
        lines.append(row(suite, entry))
        lines.extend(row(f"  {task} {t['instruction']}", t) for task, t in entry["tasks"].items())
    if summary["average"] is not None:
        lines.append(f"{'average over suites':<44} {'':>9} {100 * summary['average']:>6.1f}%")
    return "\n".join(lines)


def plot_results(summary: dict[str, Any], path: Path) -> Path | None:
    """A bar per suite with its Wilson interval; None (and a log line) without matplotlib (the plot extra)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        log.warning("results.png not drawn: it needs matplotlib (pip install 'glad-featcache[plot]')")
        return None
    names = list(summary["suites"])
    rates = [100 * summary["suites"][n]["rate"] for n in names]
    errors = [[r - 100 * summary["suites"][n]["wilson95"][0] for n, r in zip(names, rates, strict=True)],
              [100 * summary["suites"][n]["wilson95"][1] - r for n, r in zip(names, rates, strict=True)]]
    figure, axes = plt.subplots(figsize=(max(5, 1.2 * len(names) + 2), 3.5))
    bars = axes.bar(names, rates, yerr=errors, capsize=4, color="#4c72b0")
    axes.bar_label(bars, labels=[f"{r:.1f}" for r in rates], padding=2, fontsize=8)
    axes.set_ylim(0, 105)
    axes.set_ylabel("success rate (%)")
    title = "success rate, 95 % Wilson interval"
    if summary["average"] is not None:
        title += f"; average {100 * summary['average']:.1f} %"
    axes.set_title(title, fontsize=9)
    axes.tick_params(axis="x", labelrotation=20)
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)
    return path
