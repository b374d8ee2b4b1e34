"""Two CPU processes (gloo) against one: DDP keeps its ranks identical and validates when a rank's share runs out
early; FSDP's losses are the 1-process run's, resumed or not, on 2 processes or 1, under hsdp and with activation
checkpointing. One spawn runs every 2-process run (tests/train/distributed_worker.py); the tests read its results."""

from __future__ import annotations

import socket
from pathlib import Path
from typing import Any

import pytest
import torch
import torch.multiprocessing as mp

from glad_train import pretrain
from glad_train.data import EpochBatchSampler
from glad_train.model import load_univla
from tests.train.conftest import tiny_config
from tests.train.distributed_worker import COMMON, EARLY, run_rank

# The 1-process run the 2-process runs must equal: the same global micro-batch (1 process x 2 samples), validation
# after step 3 (where the 2-process runs stop and resume) and after step 6.
REFERENCE = COMMON | {"batch_size": 2, "eval_every": 3}
TOLERANCE = 1e-4  # 2 processes sum gradients in another order than 1
LOSSES = ("loss", "action_ce", "distill", "lr")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def two_ranks(train_store, tmp_path_factory) -> dict[str, Any]:
    base = tmp_path_factory.mktemp("two-ranks")
    mp.spawn(run_rank, args=(2, _free_port(), str(train_store), str(base)), nprocs=2, join=True)
    load = lambda name: torch.load(base / "results" / name, weights_only=False)  # noqa: E731
    return {"base": base, "ddp": [load(f"ddp-rank{r}.pt") for r in (0, 1)],
            "sharded": [load(f"sharded-rank{r}.pt") for r in (0, 1)]}


@pytest.fixture(scope="module")
def reference(train_store, tmp_path_factory):
    return pretrain(tiny_config(train_store, tmp_path_factory.mktemp("reference"), **REFERENCE))


def _timeless(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: v for k, v in r.items() if k != "samples_per_s"} for r in records]


def _curve(records: list[dict[str, Any]]) -> list[float]:
    return [r[k] for r in records for k in LOSSES if k in r]


def _assert_same_curve(got: list[dict[str, Any]], want: list[dict[str, Any]]) -> None:
    assert [r["step"] for r in got] == [r["step"] for r in want]
    assert _curve(got) == pytest.approx(_curve(want), abs=TOLERANCE)


def test_validation_shares_never_hold_an_empty_batch():
    # 11 validation frames over 2 ranks, 1 per batch: rank 0 gets 6 batches, rank 1 5 (not a 6th, empty one).
    shares = [list(EpochBatchSampler(11, 1, 0, rank, 2, shuffle=False, drop_last=False)) for rank in (0, 1)]
    assert [len(s) for s in shares] == [6, 5] and len(EpochBatchSampler(11, 1, 0, 0, 2, drop_last=False)) == 6
    assert all(shares[0]) and all(shares[1])
    assert sorted(i for share in shares for batch in share for i in batch) == list(range(11))


def test_ddp_keeps_ranks_identical_and_validates_with_a_rank_short_of_a_batch(two_ranks, reference):
    ranks = two_ranks["ddp"]
    a, b = ranks[0]["model"], ranks[1]["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert _timeless(ranks[0]["history"]) == _timeless(ranks[1]["history"])  # logged losses are all-reduced means
    assert ranks[0]["history"][-1]["samples"] == 3 * 2 * 2 * 1
    _assert_same_curve(ranks[0]["history"], reference.history[:3])
    # The mean over all 11 frames, as the 1-process run computes it.
    _assert_same_curve(ranks[0]["validation"], reference.validation[:1])
    assert (two_ranks["base"] / "ddp" / "checkpoints" / "step_00000003" / "manifest.json").is_file()


def test_fsdp_on_two_processes_equals_one_process_and_resumes_on_the_same_curve(two_ranks, reference):
    runs = two_ranks["sharded"][0]
    first, resumed = runs["fsdp-first"], runs["fsdp-resumed"]
    _assert_same_curve(first["history"] + resumed["history"], reference.history)
    _assert_same_curve(first["validation"] + resumed["validation"], reference.validation)
    assert _timeless(two_ranks["sharded"][1]["fsdp-resumed"]["history"]) == _timeless(resumed["history"])
    # Its export, gathered from both ranks' shards, is the 1-process run's student.
    exported, expected = load_univla(resumed["checkpoint"]).state_dict(), load_univla(reference.checkpoint).state_dict()
    assert all(torch.allclose(exported[k], expected[k], atol=TOLERANCE) for k in expected)
    shards = sorted(p.name for p in (Path(resumed["checkpoint"]) / "train").iterdir())
    assert shards == [".metadata", "__0_0.distcp", "__1_0.distcp"]


def test_early_fusion_under_fsdp_on_two_processes_equals_one_process(two_ranks, train_store, tmp_path):
    one = pretrain(tiny_config(train_store, tmp_path, **(REFERENCE | EARLY)))
    _assert_same_curve(two_ranks["sharded"][0]["fsdp-early"]["history"], one.history)


def test_each_rank_checksums_the_checkpoint_shards_it_wrote(two_ranks):
    rank0, rank1 = (set(two_ranks["sharded"][r]["hashed"]) for r in (0, 1))
    assert rank1 == {"__1_0.distcp"}  # its own shards, nothing else
    assert "__0_0.distcp" in rank0 and "__1_0.distcp" not in rank0 and "manifest.json" not in rank0
    assert {".metadata", "state.pt", "config.json"} <= rank0


def test_hsdp_with_activation_checkpointing_resumes_an_fsdp_checkpoint(two_ranks, reference):
    hsdp = two_ranks["sharded"][0]["hsdp-resumed"]
    _assert_same_curve(hsdp["history"], reference.history[3:])
    _assert_same_curve(hsdp["validation"], reference.validation[1:])
    assert sorted(p.name for p in (two_ranks["base"] / "hsdp" / "checkpoints").iterdir()) == ["step_00000006"]


def test_a_two_process_fsdp_checkpoint_resumes_in_one_ddp_process(two_ranks, reference, train_store, tmp_path):
    checkpoint = two_ranks["base"] / "fsdp" / "checkpoints" / "step_00000003"
    resumed = pretrain(tiny_config(train_store, tmp_path, resume=str(checkpoint), activation_checkpointing=True,
                                   **REFERENCE))
    _assert_same_curve(resumed.history, reference.history[3:])
    _assert_same_curve(resumed.validation, reference.validation[1:])
