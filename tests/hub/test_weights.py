"""``--teacher-weights ORG/REPO``: the checkpoint is downloaded once and pinned by its sha256 without loading the
model on the client; the workers load that cached file and never ask the hub."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from featcache.errors import TeacherError
from featcache.runner import ExtractOptions, extract
from featcache.sources import SourceSpec
from featcache.store import open_store
from featcache.teachers.common.checkpoints import file_sha256
from featcache.teachers.registry import build_teacher, resolve_teacher
from featcache.teachers.vggt import weights as vggt_weights
from tests.hub.helpers import DATASET, WEIGHTS


@pytest.fixture
def loads(monkeypatch) -> list[str]:
    """Every checkpoint file whose tensors are read (``read_state_dict``), in this process."""
    read = vggt_weights.read_state_dict
    loaded: list[str] = []

    def recording(path):
        loaded.append(str(path))
        return read(path)

    monkeypatch.setattr(vggt_weights, "read_state_dict", recording)
    return loaded


def test_hub_weights_are_pinned_without_loading_the_model(hub, repos, checkpoint, loads, tmp_path):
    spec = resolve_teacher("vggt-tiny", weights=WEIGHTS, grid=(4, 4))
    assert loads == []  # only the safetensors header was read
    assert hub.downloads(WEIGHTS) == ["model.safetensors"]
    cached = tmp_path / "home" / "huggingface" / "hub" / "models--lab--vggt-tiny" / "snapshots" / repos[WEIGHTS]
    assert spec.weights == str(cached / "model.safetensors")
    assert spec.weights_sha256 == file_sha256(checkpoint)

    requests_before = len(hub.requests)
    summary = extract(SourceSpec(repo_id=DATASET), spec, ExtractOptions(out=str(tmp_path / "s.zarr"),
                                                                           frames_per_shard=2, workers=0))  # fmt: skip
    assert summary.complete
    assert loads == [spec.weights]  # the worker loaded the cached file, once
    assert [r for r in hub.requests[requests_before:] if r.repo == WEIGHTS] == []
    teacher = open_store(tmp_path / "s.zarr").provenance.teacher
    assert (teacher.weights, teacher.weights_sha256) == (spec.weights, file_sha256(checkpoint))

    # A second resolution finds the file in the cache: the hub only names the branch's commit.
    assert resolve_teacher("vggt-tiny", weights=WEIGHTS, grid=(4, 4)) == spec
    assert hub.downloads(WEIGHTS) == ["model.safetensors"]


def test_a_worker_process_loads_the_cached_file(hub, repos, tmp_path):
    """A real dask worker (another process, which inherits HF_ENDPOINT and the caches) asks nothing of the hub for
    the weights: it loads the file the client pinned."""
    spec = resolve_teacher("vggt-tiny", weights=WEIGHTS, grid=(4, 4))
    requests_before = len(hub.requests)
    options = ExtractOptions(out=str(tmp_path / "s.zarr"), frames_per_shard=4, workers=1)
    summary = extract(SourceSpec(repo_id=DATASET), spec, options)
    assert summary.complete and summary.shards_done == 2
    assert [r for r in hub.requests[requests_before:] if r.repo == WEIGHTS] == []
    assert open_store(tmp_path / "s.zarr").provenance.teacher.weights_sha256 == spec.weights_sha256


def test_a_changed_cached_file_is_refused_by_the_worker(hub, repos, tmp_path):
    spec = resolve_teacher("vggt-tiny", weights=WEIGHTS, grid=(4, 4))
    blob = Path(spec.weights).resolve()
    changed = bytearray(blob.read_bytes())
    changed[-1] ^= 0xFF  # one bit of the last tensor's data: still a loadable checkpoint, another sha256
    blob.write_bytes(changed)
    with pytest.raises(TeacherError, match="changed since the run started"):
        build_teacher(spec)


def test_latent_action_model_weights_by_hub_id(hub, reference_dir, tmp_path):
    """``--teacher univla-lam --teacher-weights ORG/REPO`` downloads the repo's ``lam-stage-2.ckpt`` once, checks it
    fits and pins it by sha256; a second resolution finds it in the cache."""
    from featcache.teachers.lam.config import LAMConfig

    ckpt = reference_dir / "lam_tiny_ref_a" / "lam_tiny_ref_a.ckpt"
    config = tmp_path / "lam.json"
    config.write_text(json.dumps(json.loads((reference_dir / "lam_tiny_ref_a" / "lam_tiny_ref_a.json").read_text())
                                 ["config"]))  # fmt: skip
    commit = hub.publish("model", "lab/lam-tiny", {"lam-stage-2.ckpt": ckpt.read_bytes(), "README.md": b"lam"})
    spec = resolve_teacher("univla-lam", config=config, weights="lab/lam-tiny")
    assert hub.downloads("lab/lam-tiny") == ["lam-stage-2.ckpt"]
    assert Path(spec.weights).name == "lam-stage-2.ckpt" and commit in spec.weights
    assert spec.weights_sha256 == file_sha256(ckpt) and spec.config == LAMConfig.from_dict(json.loads(config.read_text()))
    assert resolve_teacher("univla-lam", config=config, weights="lab/lam-tiny") == spec
    assert hub.downloads("lab/lam-tiny") == ["lam-stage-2.ckpt"]
