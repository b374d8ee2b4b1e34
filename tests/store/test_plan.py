"""What a run does to a store (featcache.store.plan): a pure decision, tested as a table of what is there against
what is asked, with no filesystem."""

from __future__ import annotations

import pytest

from featcache.errors import DatasetChangedError, StoreMismatchError
from featcache.store.plan import Action, Found, HeldArray, OtherArray, plan_store

SAME = HeldArray()
GROWN = HeldArray(grows=True)
MOVED = HeldArray(moved=True)
DONE = HeldArray(up_to_date=True)
OTHER_SETTINGS = HeldArray(differences=("teacher.layer: store has 23, asked for 0",))
FIRST_EPISODES_CHANGED = HeldArray(dataset_changed="dataset d: its first 4 episodes are no longer those")
CODES = OtherArray(same_place=True, of_another_dataset=False, of_an_unrelated_dataset=False, refusal="")
CODES_OF_BEFORE = OtherArray(same_place=True, of_another_dataset=True, of_an_unrelated_dataset=False, refusal="")
CODES_ELSEWHERE = OtherArray(same_place=False, of_another_dataset=True, of_an_unrelated_dataset=True,
                             refusal="not the one the latent_actions array was made from")  # fmt: skip


def found(exists=True, **facts) -> Found:
    return Found(path="s.zarr", dataset="d", exists=exists, **facts)


@pytest.mark.parametrize(
    ("there", "rebuild", "identical", "action", "stale"),
    [
        (found(exists=False), False, False, Action.CREATE, ()),
        (found(), False, False, Action.ADD, ()),  # a store of other arrays only
        (found(others={"latent_actions": CODES}), False, False, Action.ADD, ()),
        (found(array=SAME), False, False, Action.RESUME, ()),
        (found(array=GROWN), False, False, Action.GROW, ()),
        (found(array=DONE), False, False, Action.NOTHING, ()),
        (found(array=DONE, content_changed="a video changed"), True, False, Action.REBUILD, ()),
        (found(array=SAME), True, False, Action.RESUME, ()),  # nothing to replace: resumed as it is
        (found(array=GROWN), True, False, Action.GROW, ()),
        (found(array=SAME), True, True, Action.REBUILD, ()),
        (found(array=OTHER_SETTINGS), True, False, Action.REBUILD, ()),
        (found(array=FIRST_EPISODES_CHANGED), True, False, Action.REBUILD, ()),
        (found(damaged=True), True, False, Action.REBUILD, ()),
        (found(exists=False), True, True, Action.CREATE, ()),
        (found(array=SAME, content_changed="a video changed", others={"latent_actions": CODES}), True, False,
         Action.REBUILD, ("latent_actions",)),  # fmt: skip
        (found(array=SAME, others={"latent_actions": CODES_OF_BEFORE}), True, False, Action.REBUILD,
         ("latent_actions",)),  # fmt: skip
        (found(others={"latent_actions": CODES_OF_BEFORE}), True, False, Action.REBUILD, ("latent_actions",)),
        (found(array=SAME, others={"latent_actions": CODES_OF_BEFORE}), False, False, Action.RESUME, ()),
    ],
)
def test_what_a_run_does_to_a_store(there, rebuild, identical, action, stale):
    plan = plan_store(there, rebuild=rebuild, rebuild_identical=identical)
    assert (plan.action, plan.stale) == (action, stale)


def test_a_dataset_at_a_new_place_is_recorded_and_resumed():
    assert plan_store(found(array=MOVED)).relocate and not plan_store(found(array=SAME)).relocate


@pytest.mark.parametrize(
    ("there", "rebuild", "error", "message"),
    [
        (found(array=OTHER_SETTINGS), False, StoreMismatchError, r"made with other settings \(teacher.layer"),
        (found(array=FIRST_EPISODES_CHANGED), False, DatasetChangedError, "first 4 episodes .*; recompute the store"),
        (found(array=SAME, content_changed="a video changed"), False, DatasetChangedError,
         "dataset d: a video changed since store s.zarr was made from it"),  # fmt: skip
        (found(array=SAME, others={"latent_actions": CODES_ELSEWHERE}), False, DatasetChangedError,
         "not the one the latent_actions array"),  # fmt: skip
        # A rebuild recomputes the other arrays of a dataset that changed, never those of another dataset.
        (found(array=OTHER_SETTINGS, others={"latent_actions": CODES_ELSEWHERE}), True, DatasetChangedError,
         "not the one the latent_actions array"),  # fmt: skip
    ],
)
def test_what_a_run_refuses(there, rebuild, error, message):
    with pytest.raises(error, match=message):
        plan_store(there, rebuild=rebuild)


def test_a_damaged_store_is_not_read_for_its_content_or_its_other_arrays():
    damaged = found(damaged=True, content_changed="a video changed", others={"latent_actions": CODES_ELSEWHERE})
    assert plan_store(damaged, rebuild=True).action is Action.REBUILD
