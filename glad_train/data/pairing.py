"""Opening a dataset with its feature store: the store must have been made from this dataset, camera and grid."""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from featcache import (
    DATASET_FILES,
    FEATURES,
    LATENT_ACTIONS,
    DatasetInfo,
    FeatureStore,
    MissingArrayError,
    MissingRowsError,
    SourceSpec,
    content_check,
    open_source,
    open_store,
    recorded_sources,
)
from glad_train.errors import ConfigError, DataMismatchError

log = logging.getLogger("glad_train")

__all__ = [
    "PairedData",
    "check_rows_written",
    "frames_of",
    "open_latent_actions",
    "open_paired",
    "split_episodes",
]


@dataclass(frozen=True)
class PairedData:
    """A dataset and a store checked against each other."""

    root: str
    cache: str
    camera: str
    info: DatasetInfo
    store: FeatureStore
    grid: tuple[int, int]  # the teacher's pooled grid, rows x columns
    feature_dim: int
    frame_shape: tuple[int, int]  # (H, W) of the camera's frames
    quarantined: frozenset[int] = frozenset()  # episodes without targets for this camera (left out of training)
    array: str = FEATURES  # the store array of the targets

    def usable(self, episodes: list[int]) -> list[int]:
        return [e for e in episodes if e not in self.quarantined]

    @property
    def num_patches(self) -> int:
        return self.grid[0] * self.grid[1]

    @property
    def preprocessing(self) -> str:
        return self.store.provenance.teacher.params["preprocessing"]


def open_paired(cache: str, root: str | None = None, camera: str | None = None,
                verify_checksums: bool = True, array: str = FEATURES) -> PairedData:
    """Open the store at ``cache`` (its ``array`` of targets) and its dataset (``root``, default: the one named in
    its provenance).

    Raises ``DataMismatchError`` naming what differs when the store was made from another dataset or lacks the
    camera, and ``MissingRowsError`` when the store is not complete for that camera.
    """
    store = open_store(cache, verify_checksums=verify_checksums, array=array)
    recorded = store.provenance.dataset
    published = store.published
    if published is None:
        raise MissingRowsError(
            f"store {cache} has never been completed, so it serves no targets yet; finish it with `featcache extract` "
            "(it resumes)"
        )
    if root is None:
        root = recorded.root
        if not root:
            raise ConfigError(f"store {cache} names no dataset root; give --root")
        if not Path(root).is_dir():
            raise ConfigError(
                f"store {cache} was made from the dataset at {root!r}, which is not there from here "
                "(a relative root is relative to where `featcache extract` ran); give --root"
            )
    camera = camera or store.cameras[0]
    if camera not in store.cameras:
        raise DataMismatchError(f"store {cache} has no camera {camera!r}; it has {', '.join(store.cameras)}")
    source = open_source(SourceSpec(root=str(root)))
    # A dataset that grew since the store was published: train on the episodes the store covers.
    covered = min(published.num_episodes, len(source.info.episodes))
    if len(source.info.episodes) > covered:
        log.warning("dataset %s has %d episodes, store %s covers the first %d: training on those (bring the store up "
                    "to date with featcache run or featcache extract to train on all)", root,
                    len(source.info.episodes), cache, covered)  # fmt: skip
    info = replace(
        source.info,
        episodes=source.info.episodes[:covered],
        episode_fingerprints=source.info.episode_fingerprints[:covered],
    )
    differences = []
    if published.fingerprint != info.fingerprint:
        differences.append(f"fingerprint: store {published.fingerprint}, dataset {info.fingerprint}")
    if store.num_frames != info.num_frames:
        differences.append(f"frames: store {store.num_frames}, dataset {info.num_frames}")
    if published.num_episodes != len(info.episodes):
        differences.append(f"episodes: store {published.num_episodes}, dataset {len(info.episodes)}")
    if camera not in info.cameras:
        differences.append(f"camera {camera!r}: in the store, not in the dataset (it has {', '.join(info.cameras)})")
    if differences:
        raise DataMismatchError(
            f"store {cache} was not made from the dataset at {root} ({'; '.join(differences)}); "
            "extract a store from this dataset, or give the --root it was made from"
        )
    changed = content_check(info, recorded_sources, DATASET_FILES, update_cache=False)(Path(cache))  # a reader: hashes what changed, records nothing
    if changed:
        raise DataMismatchError(
            f"dataset {root}: {changed} since store {cache} was made from it, so its targets are not of these images; "
            "recompute the store with `featcache run SPEC --rebuild` (or `featcache extract --overwrite`)"
        )
    if not store.provenance.teacher.real_teacher:
        log.warning("the %s array of store %s (teacher %s) was made with random weights (--random-init): not a real "
                    "teacher (demos only)", store.layout.array, cache, store.provenance.teacher.name)  # fmt: skip
    grid = tuple(store.provenance.teacher.params["grid"])
    if grid[0] * grid[1] != store.layout.num_patches:
        raise DataMismatchError(
            f"store {cache}: teacher grid {grid[0]}x{grid[1]} does not match its {store.layout.num_patches} patches"
        )
    episode_index = store.episode_index(camera)[: store.num_frames]
    expected_episodes, _ = info.frame_indices()
    if not np.array_equal(episode_index, expected_episodes):
        raise DataMismatchError(f"store {cache}: its rows' episode indices differ from the dataset's episodes")
    return PairedData(
        root=str(root),
        cache=str(cache),
        camera=camera,
        info=info,
        store=store,
        grid=(grid[0], grid[1]),
        feature_dim=store.layout.feature_dim,
        frame_shape=source.frame_shape(camera),
        array=array,
        quarantined=frozenset(q.episode for q in store.quarantine if q.camera == camera),
    )


def split_episodes(num_episodes: int, val: float) -> tuple[list[int], list[int]]:
    """(train, validation) episode indices: the last ``val`` episodes (a count >= 1, or a fraction < 1)."""
    count = int(val) if val >= 1 else int(round(val * num_episodes))
    if val > 0:
        count = max(count, 1)
    if count >= num_episodes:
        shown = int(val) if val >= 1 else val  # a count, as it was given
        raise ConfigError(f"--val-episodes {shown} leaves no training episodes (the dataset has {num_episodes})")
    episodes = list(range(num_episodes))
    return episodes[: num_episodes - count], episodes[num_episodes - count :]


def frames_of(info: DatasetInfo, episodes: list[int]) -> np.ndarray:
    """Global frame indices of ``episodes``, in order."""
    spans = [np.arange(info.episodes[e].start, info.episodes[e].stop) for e in episodes]
    return np.concatenate(spans).astype(np.int64) if spans else np.zeros(0, dtype=np.int64)


def check_rows_written(paired: PairedData, frames: np.ndarray, store: FeatureStore | None = None) -> None:
    """Raise ``MissingRowsError`` now, not mid-run, when a frame's row is not in ``store`` (default: the
    features)."""
    store = store or paired.store
    layout = store.layout
    needed = set(np.unique(frames // layout.frames_per_shard).tolist())
    missing = sorted(needed - store.done_shards(paired.camera, refresh=True))
    if missing:
        rows = int(np.isin(frames // layout.frames_per_shard, missing).sum())
        what = "target" if layout.array != LATENT_ACTIONS else "latent action"
        raise MissingRowsError(
            f"store {paired.cache}: camera {paired.camera}: {rows} frames of the training data have no {what} yet "
            f"(shards {', '.join(map(str, missing[:8]))}{' …' if len(missing) > 8 else ''}); finish the extraction "
            "with `featcache extract` (it resumes)"
        )


def open_latent_actions(paired: PairedData, verify_checksums: bool = True, window: int | None = None) -> FeatureStore:
    """The store's latent-action codes, checked to cover the episodes and camera the features are trained on;
    ``window``: the pair window the run needs, named in the command a store without codes is told to run.

    Raises ``ConfigError`` for a store without them, ``DataMismatchError`` where they were made from another state
    of the dataset or lack the camera, ``MissingRowsError`` where they are not published yet.
    """
    try:
        codes = open_store(paired.cache, verify_checksums=verify_checksums, array=LATENT_ACTIONS)
    except MissingArrayError:
        raise ConfigError(
            f"store {paired.cache} holds no latent actions: extract them into it with `featcache extract --teacher "
            f"univla-lam --teacher-weights lam-stage-2.ckpt{f' --lam-window {window}' if window else ''} --out "
            f"{paired.cache}`" + ("" if window else ", or give --action-column COLUMN")
        ) from None
    if codes.published is None:
        raise MissingRowsError(
            f"store {paired.cache}: its latent actions have never been completed; finish them with `featcache "
            "extract --teacher univla-lam` (it resumes)"
        )
    if paired.camera not in codes.cameras:
        raise DataMismatchError(
            f"store {paired.cache} has latent actions of {', '.join(codes.cameras)}, not of camera {paired.camera!r}"
        )
    # The store's arrays are of one dataset (its writer refuses any other): only their extent can differ.
    episodes = len(paired.info.episodes)
    if codes.published.num_episodes < episodes:
        raise DataMismatchError(
            f"store {paired.cache}: its latent actions cover {codes.published.num_episodes} episodes of the dataset "
            f"and its features {episodes}; bring them up to date with `featcache extract --teacher univla-lam`"
        )
    return codes

