"""The test hub (``server.py``) with everything pointed at it: ``HF_ENDPOINT``, and every cache (huggingface_hub's,
lerobot's, datasets') in the test's own folder. A guard refuses, and fails the test for, any connection or name lookup
that would leave the machine."""

from __future__ import annotations

import json
import types
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.hub.helpers import CAMERA, DATASET, README, WEIGHTS, RemoteGuard
from tests.hub.server import HubServer, folder_files


@pytest.fixture
def remote_guard(monkeypatch) -> Iterator[RemoteGuard]:
    guard = RemoteGuard()
    guard.install(monkeypatch)
    yield guard
    assert not guard.refused, f"tried to leave the machine: {guard.refused}"


@pytest.fixture(scope="session")
def hub_server() -> Iterator[HubServer]:
    server = HubServer()
    server.start()
    yield server
    server.stop()


def _point_at(url: str, home: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``HF_ENDPOINT`` at ``url``, caches and token under ``home``, online, no proxy: in the environment (for what
    reads it later, and for child processes) and in the constants huggingface_hub, lerobot and datasets computed
    from it when they were imported."""
    import datasets.config
    import huggingface_hub
    import huggingface_hub.file_download
    import huggingface_hub.utils._http
    from huggingface_hub import constants
    from lerobot.datasets import dataset_metadata, lerobot_dataset
    from lerobot.utils import constants as lerobot_constants

    hf_home, lerobot_home = home / "huggingface", home / "lerobot"
    environment = {
        "HF_ENDPOINT": url,
        "HF_HOME": str(hf_home),
        "HF_LEROBOT_HOME": str(lerobot_home),
        "HF_HUB_DISABLE_TELEMETRY": "1",
        "HF_HUB_DISABLE_UPDATE_CHECK": "1",
        "NO_PROXY": "127.0.0.1,localhost",
    }
    for name, value in environment.items():
        monkeypatch.setenv(name, value)
    for name in ("HF_TOKEN", "HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE", "HF_HUB_CACHE", "HUGGINGFACE_HUB_CACHE",
                 "HF_DATASETS_CACHE", "HTTP_PROXY", "HTTPS_PROXY", "ALL_PROXY", "http_proxy", "https_proxy",
                 "all_proxy"):  # fmt: skip
        monkeypatch.delenv(name, raising=False)
    hub_constants = {
        "ENDPOINT": url,
        "HUGGINGFACE_CO_URL_TEMPLATE": url + "/{repo_id}/resolve/{revision}/{filename}",
        "HF_HOME": str(hf_home),
        "HF_HUB_CACHE": str(hf_home / "hub"),
        "HF_TOKEN_PATH": str(hf_home / "token"),
        "HF_STORED_TOKENS_PATH": str(hf_home / "stored_tokens"),
        "HF_HUB_OFFLINE": False,
        "HF_HUB_DISABLE_TELEMETRY": True,
    }
    for name, value in hub_constants.items():
        monkeypatch.setattr(constants, name, value)
    for module in (lerobot_constants, dataset_metadata):
        monkeypatch.setattr(module, "HF_LEROBOT_HOME", lerobot_home)
        monkeypatch.setattr(module, "HF_LEROBOT_HUB_CACHE", lerobot_home / "hub")
    monkeypatch.setattr(lerobot_dataset, "HF_LEROBOT_HUB_CACHE", lerobot_home / "hub")
    monkeypatch.setattr(datasets.config, "HF_DATASETS_CACHE", hf_home / "datasets")
    # huggingface_hub waits up to seconds between its retries of a 5xx or of a dropped download; the tests do not.
    no_wait = types.SimpleNamespace(sleep=lambda seconds: None)
    monkeypatch.setattr(huggingface_hub.utils._http, "time", no_wait)
    monkeypatch.setattr(huggingface_hub.file_download, "time", no_wait)
    # Its pooled client may predate this environment (proxies, connections to another test's hub).
    huggingface_hub.close_session()


def _forget_opened() -> None:
    """In-process workers keep the sources and teachers they opened (functools caches in the runner's task module):
    a test must not read another test's cache folders."""
    from featcache.runner import task

    for value in vars(task).values():
        if callable(getattr(value, "cache_clear", None)):
            value.cache_clear()


@pytest.fixture
def hub(hub_server, remote_guard, tmp_path, monkeypatch) -> Iterator[HubServer]:
    """The test hub, empty; this process (and its children) pointed at it, with empty caches."""
    import huggingface_hub

    hub_server.reset()
    _forget_opened()
    _point_at(hub_server.url, tmp_path / "home", monkeypatch)
    yield hub_server
    huggingface_hub.close_session()
    _forget_opened()
    assert not hub_server.bugs, hub_server.bugs[0]
    hosts = {f"127.0.0.1:{hub_server.port}", f"localhost:{hub_server.port}"}
    assert {r.host for r in hub_server.requests} <= hosts
    assert "unknown" not in hub_server.routes(), [r for r in hub_server.requests if r.route == "unknown"]


@pytest.fixture
def offline(monkeypatch) -> Callable[[bool], None]:
    """``offline()`` sets ``HF_HUB_OFFLINE=1``, ``offline(False)`` unsets it, as a user's shell would."""
    from huggingface_hub import constants

    def switch(on: bool = True) -> None:
        monkeypatch.setattr(constants, "HF_HUB_OFFLINE", on)
        monkeypatch.setenv("HF_HUB_OFFLINE", "1" if on else "0")

    return switch


@dataclass(frozen=True)
class Release:
    """A LeRobot v3.0 dataset as a repo serves it, and the same folder for a local ``--root`` run."""

    root: Path
    files: dict[str, bytes]
    num_frames: int


def _release(folder: Path, lengths: list[int], seed: int) -> Release:
    from featcache.sample import write_sample_dataset

    root = write_sample_dataset(folder, lengths=lengths, cameras={CAMERA: "video"}, image_size=(48, 64), seed=seed)
    files = folder_files(root) | {"README.md": README, ".gitattributes": b"*.parquet filter=lfs\n*.mp4 filter=lfs\n"}
    return Release(root, files, sum(lengths))


@pytest.fixture(scope="session")
def release(tmp_path_factory) -> Release:
    return _release(tmp_path_factory.mktemp("release") / "tabletop", [3, 2], seed=0)


@pytest.fixture(scope="session")
def newer_release(tmp_path_factory) -> Release:
    """Another commit of the same dataset: one more episode."""
    return _release(tmp_path_factory.mktemp("newer") / "tabletop", [3, 2, 2], seed=1)


@pytest.fixture(scope="session")
def checkpoint(tmp_path_factory) -> Path:
    """A vggt-tiny checkpoint laid out as facebook/VGGT-1B's ``model.safetensors``: ``aggregator.*`` keys, and a head
    key the teacher ignores."""
    import torch
    from safetensors.torch import save_file

    from featcache.teachers.vggt import PRESETS, random_aggregator

    aggregator = random_aggregator(PRESETS["vggt-tiny"], seed=5)
    tensors = {f"aggregator.{k}": v.detach().clone().contiguous() for k, v in aggregator.state_dict().items()}
    tensors["camera_head.empty_pose_tokens"] = torch.zeros(1, 1, 9)
    path = tmp_path_factory.mktemp("weights") / "model.safetensors"
    save_file(tensors, path)
    return path


@pytest.fixture
def repos(hub, release, checkpoint) -> dict[str, str]:
    """The dataset (its ``v3.0`` tag and ``main`` at one commit) and the weights repo; their commit shas."""
    weights = {"model.safetensors": checkpoint.read_bytes(), "config.json": json.dumps({}).encode(),
               "README.md": README}  # fmt: skip
    return {
        DATASET: hub.publish("dataset", DATASET, release.files, tags=("v3.0",)),
        WEIGHTS: hub.publish("model", WEIGHTS, weights),
    }
