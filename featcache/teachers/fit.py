"""Whether a checkpoint's tensors fit a model: one check, for every teacher's strict loading."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from featcache.errors import WeightsMismatchError

__all__ = ["fit_problems", "refuse_misfit"]

_MAX_LISTED = 12


def _listing(kind: str, items: list[str]) -> str:
    shown = ", ".join(items[:_MAX_LISTED])
    more = f" (and {len(items) - _MAX_LISTED} more)" if len(items) > _MAX_LISTED else ""
    return f"{kind} {len(items)}: {shown}{more}"


def fit_problems(expected: Mapping[str, tuple[int, ...]], found: Mapping[str, Any]) -> list[str]:
    """``"missing N: …"``, ``"unexpected N: …"``, ``"mis-shaped N: …"`` (each listing its keys) for what of
    ``found`` (shapes, or tensors: anything with a ``shape``) differs from the ``expected`` key → shape; empty where
    it fits."""
    found = {k: tuple(getattr(v, "shape", v)) for k, v in found.items()}
    missing = sorted(set(expected) - set(found))
    unexpected = sorted(set(found) - set(expected))
    misshaped = sorted(
        f"{k} (checkpoint {list(found[k])}, config {list(expected[k])})"
        for k in set(expected) & set(found)
        if found[k] != tuple(expected[k])
    )
    return [
        _listing(kind, items)
        for kind, items in (("missing", missing), ("unexpected", unexpected), ("mis-shaped", misshaped))
        if items
    ]


def refuse_misfit(expected: Mapping[str, tuple[int, ...]], found: Mapping[str, Any], source: str, what: str) -> None:
    """Raise ``WeightsMismatchError`` listing ``fit_problems``, where there are any: ``source`` "does not fit the
    ``what`` config"."""
    problems = fit_problems(expected, found)
    if problems:
        raise WeightsMismatchError(f"{source} does not fit the {what} config: " + "; ".join(problems))
