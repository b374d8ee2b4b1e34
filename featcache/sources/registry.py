"""Dataset presets shipped in ``featcache/datasets.toml``."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from importlib import resources

from featcache.errors import SourceError
from featcache.sources.base import SourceSpec
from featcache.sources.formats import DEFAULT_FORMAT

__all__ = ["DatasetPreset", "dataset_preset", "dataset_presets", "resolve_source"]


@dataclass(frozen=True)
class DatasetPreset:
    name: str
    cameras: tuple[str, ...]
    repo_id: str = ""  # a hub repo; none for an RLDS folder, which is on disk only
    description: str = ""
    format: str = DEFAULT_FORMAT  # a registered format (featcache.sources.formats): lerobot (v2.0, v2.1, v3.0: local
    # or from the hub) or rlds (a local folder)
    version: str = ""  # the copy's LeRobot codebase version
    fps: float = 0.0
    episodes: int = 0
    frames: int = 0
    lam_window: int | None = None  # the latent-action window UniVLA uses for this data


def dataset_presets() -> dict[str, DatasetPreset]:
    data = tomllib.loads(resources.files("featcache").joinpath("datasets.toml").read_text())
    return {name: DatasetPreset(name, **(entry | {"cameras": tuple(entry["cameras"])})) for name, entry in data.items()}


def dataset_preset(name: str) -> DatasetPreset:
    presets = dataset_presets()
    if name not in presets:
        raise SourceError(f"unknown dataset preset {name!r}; known: {', '.join(sorted(presets))}")
    return presets[name]


def resolve_source(
    dataset: str | None = None,
    root: str | None = None,
    repo_id: str | None = None,
    cameras: tuple[str, ...] = (),
    revision: str | None = None,
    rlds: str | None = None,
) -> SourceSpec:
    """A preset's location and cameras, overridden by whatever is given explicitly; ``rlds``: a folder that must
    be an RLDS dataset."""
    if rlds is not None and (root is not None or repo_id is not None):
        raise SourceError("give one of --rlds DIR, --root DIR and --repo-id ID")
    fmt = "rlds" if rlds is not None else None
    root = rlds if rlds is not None else root
    if dataset is not None:
        preset = dataset_preset(dataset)
        if preset.format == "rlds" and root is None:
            raise SourceError(f"dataset preset {dataset!r} is an RLDS folder on disk (there is no hub copy to fetch): "
                              "give --rlds DIR, the folder holding its dataset_info.json and TFRecord shards")
        return SourceSpec(root=root, repo_id=repo_id or preset.repo_id, revision=revision,
                          cameras=cameras or preset.cameras,
                          format=fmt or (preset.format if preset.format != DEFAULT_FORMAT else None))  # fmt: skip
    if root is None and repo_id is None:
        raise SourceError("give a dataset: --dataset NAME, --rlds DIR, --root DIR or --repo-id ID")
    return SourceSpec(root=root, repo_id=repo_id, revision=revision, cameras=cameras, format=fmt)
