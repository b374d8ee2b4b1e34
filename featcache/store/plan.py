"""What a run does to a store: a pure decision over what is there (``Found``), for ``extract``
(``featcache.store.lifecycle.prepare_store``) and ``featcache run`` (``featcache.jobs.run``) alike.

No filesystem here: ``lifecycle.survey_store`` reads the store into a ``Found``; ``plan_store`` decides, refusing
with the error a user reads; ``prepare_store`` carries the plan out.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum

from featcache.errors import DatasetChangedError, StoreMismatchError

__all__ = ["Action", "Found", "HeldArray", "OtherArray", "StorePlan", "plan_store", "settle"]

REMEDY = "replace it with --overwrite (featcache extract) or --rebuild (featcache run), or choose another --out"
RECOMPUTE = "recompute the store with --overwrite (featcache extract) or --rebuild (featcache run)"


class Action(StrEnum):
    CREATE = "create"  # a new store holding the array
    ADD = "add"  # the array added to a store holding others
    RESUME = "resume"  # the array's shards left computed
    GROW = "grow"  # the array grown to the dataset's new episodes, then resumed
    REBUILD = "rebuild"  # a replacement built beside the store (itself created, resumed, grown or added to)
    NOTHING = "nothing"  # complete, published and verified for this dataset (``featcache run`` only asks)


@dataclass(frozen=True)
class HeldArray:
    """The store's array of the kind the run fills, against the one it would make."""

    differences: tuple[str, ...] = ()  # settings that differ (``Provenance.identity_differences``)
    # Why its dataset is not the one asked for (its first episodes changed), without the remedy; None: the same
    # dataset, or one grown from it.
    dataset_changed: str | None = None
    grows: bool = False  # the dataset has episodes the array does not
    moved: bool = False  # the same dataset, found at another folder or repo id
    up_to_date: bool = False  # complete, published for this very dataset, verified at the level asked


@dataclass(frozen=True)
class OtherArray:
    """Another array of the store, against the dataset the run reads."""

    same_place: bool  # made from the dataset's folder or repo (its content may have changed since)
    of_another_dataset: bool  # not of this dataset, nor grown into it
    of_an_unrelated_dataset: bool  # of another dataset, nor an earlier state of this one in its history
    refusal: str  # what a user reads where it refuses the run


@dataclass(frozen=True)
class Found:
    """What is at the store's path, as read before deciding."""

    path: str  # for messages
    dataset: str  # the dataset's folder, for messages
    exists: bool = False  # something is at the path
    damaged: bool = False  # a store featcache wrote that cannot be opened
    array: HeldArray | None = None  # None: the store holds no such array (or there is no store)
    content_changed: str | None = None  # what changed in the dataset files its rows were decoded from
    others: Mapping[str, OtherArray] = field(default_factory=dict)

    @property
    def readable(self) -> bool:
        return self.exists and not self.damaged


@dataclass(frozen=True)
class StorePlan:
    action: Action
    # The store's other arrays made from the dataset before it changed: rebuilt into the same replacement.
    stale: tuple[str, ...] = ()
    relocate: bool = False  # record the dataset's new folder or repo id (the same content)

    @property
    def replacing(self) -> bool:
        return self.action is Action.REBUILD


def settle(exists: bool, array: HeldArray | None) -> Action:
    """What a run does where it writes in place: a store created, an array added, grown or resumed."""
    if array is None:
        return Action.ADD if exists else Action.CREATE
    return Action.GROW if array.grows else Action.RESUME


def plan_store(found: Found, rebuild: bool = False, rebuild_identical: bool = False) -> StorePlan:
    """The plan for ``found``; raises the refusal where the run may not go on.

    ``rebuild``: build a replacement beside the store (unless ``rebuild_identical``, only where the array there
    differs from the one asked for, or its dataset changed); the store's other arrays of the dataset before it
    changed are rebuilt with it (``stale``). Without it, an array made with other settings, a dataset whose first
    episodes or content changed, or one that is not the dataset of the store's other arrays, is refused."""
    array, changed = found.array, found.content_changed if found.readable else None
    stale: tuple[str, ...] = ()
    if rebuild and found.readable:
        stale = tuple(name for name, other in found.others.items()
                      if other.same_place and (changed or other.of_another_dataset))  # fmt: skip
    holds_these_rows = array is not None and not array.differences and array.dataset_changed is None
    if rebuild and not rebuild_identical and not changed and not stale and holds_these_rows:
        rebuild = False  # nothing to replace: the same settings, the same dataset; resumed and grown as it is
    replacing = rebuild and (array is not None or found.damaged or bool(stale))
    if not replacing and array is not None:
        if array.differences:
            raise StoreMismatchError(f"store {found.path} was made with other settings "
                                     f"({'; '.join(array.differences)}); {REMEDY}")  # fmt: skip
        if array.dataset_changed is not None:
            raise DatasetChangedError(f"{array.dataset_changed}; {RECOMPUTE}")
        if array.up_to_date and not changed:
            return StorePlan(Action.NOTHING)
    if found.readable:
        # A rebuild recomputes the other arrays of a dataset that changed, never those of another dataset.
        for name, other in found.others.items():
            if name not in stale and (other.of_another_dataset if rebuild else other.of_an_unrelated_dataset):
                raise DatasetChangedError(other.refusal)
    if changed and not rebuild:
        raise DatasetChangedError(f"dataset {found.dataset}: {changed} since store {found.path} was made from it; "
                                  f"{RECOMPUTE}")  # fmt: skip
    if replacing:
        return StorePlan(Action.REBUILD, stale)
    return StorePlan(settle(found.exists, array), stale, relocate=array is not None and array.moved)
