"""Whether a checkpoint's tensors fit a model: one check, for every teacher's strict loading, and which of a
checkpoint's tensors are a trunk's (``TrunkKeys``: the rest, its heads, are ignored)."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from featcache.errors import WeightsMismatchError, listed
from featcache.teachers.common.checkpoints import checkpoint_shapes

__all__ = ["TrunkKeys", "fit_problems", "refuse_misfit"]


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
        f"{kind} {len(items)}: {listed(items)}"
        for kind, items in (("missing", missing), ("unexpected", unexpected), ("mis-shaped", misshaped))
        if items
    ]


def refuse_misfit(expected: Mapping[str, tuple[int, ...]], found: Mapping[str, Any], source: str, what: str) -> None:
    """Raise ``WeightsMismatchError`` listing ``fit_problems``, where there are any: ``source`` "does not fit the
    ``what`` config"."""
    problems = fit_problems(expected, found)
    if problems:
        raise WeightsMismatchError(f"{source} does not fit the {what} config: " + "; ".join(problems))


@dataclass(frozen=True)
class TrunkKeys:
    """Which tensors of a published checkpoint are a trunk's, under what names the trunk module takes them, and how a
    checkpoint of another model is told apart (it holds no ``marker`` key)."""

    model: str  # "a {model} checkpoint"
    marker: str  # a key prefix every checkpoint of this trunk holds
    is_trunk: Callable[[str], bool]
    strip: str = ""  # a prefix the checkpoint adds to the trunk's own names
    config_name: str = "teacher"  # "does not fit the {config_name} config"

    def trunk(self, found: Mapping[str, Any]) -> dict[str, Any]:
        return {k: v for k, v in found.items() if self.is_trunk(k)}

    def check(self, found: Mapping[str, Any], expected: Mapping[str, tuple[int, ...]], source: str) -> None:
        """Refuse, naming the tensors, a checkpoint (its tensors, or name → shape) whose trunk does not fit
        ``expected`` (a config's ``tensor_shapes``)."""
        trunk = self.trunk(found)
        if not any(k.startswith(self.marker) for k in trunk):
            raise WeightsMismatchError(f"{source} holds no '{self.marker}*' keys: not a {self.model} checkpoint")
        refuse_misfit(expected, trunk, source, self.config_name)

    def check_file(self, path: str | Path, config: Any) -> None:
        """Refuse, before any work starts and from the header alone, a checkpoint that does not fit ``config``."""
        self.check(checkpoint_shapes(path), config.tensor_shapes(), str(path))

    def tensors(self, state: Mapping[str, Any]) -> dict[str, Any]:
        """The trunk's tensors of a checkpoint's ``state``, in float32, under the module's own names."""
        return {k[len(self.strip) :]: v.float() for k, v in self.trunk(state).items()}
