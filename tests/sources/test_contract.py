"""The source contract, written once and run against every format featcache reads (LeRobot v3.0, v2.1, v2.0, RLDS)
and against a tiny format registered here: what every caller may ask of a ``FrameSource``, and the refusals the base
makes for every format. The tiny format is also extracted end to end: a new format is one module and one
``register_source_format`` call."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import featcache.sources.formats as formats
from featcache.errors import SourceError
from featcache.sources import DatasetInfo, Episode, FrameSource, SourceSpec, open_source, register_source_format
from featcache.spec import fingerprint
from tests.helpers import write_rlds_dataset, write_v2_dataset

LENGTHS = [5, 3, 4]
CAMERAS = {"observation.images.top": "video", "observation.images.wrist": "image"}


class NumpyFolder(FrameSource):
    """A made-up format: ``frames.npy`` (``[N, H, W, 3]`` uint8, one camera ``cam``), ``actions.npy`` and
    ``episodes.json`` (the episodes' lengths)."""

    def __init__(self, spec: SourceSpec) -> None:
        self.spec, self.root = spec, Path(spec.root).resolve()
        if not is_numpy_folder(self.root):
            raise SourceError(f"{self.root} is not a numpy folder (no episodes.json)")
        lengths = json.loads((self.root / "episodes.json").read_text())
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(int)
        episodes = tuple(Episode(i, int(s), n, ("stack",)) for i, (s, n) in enumerate(zip(starts, lengths)))
        height, width = np.load(self.root / "frames.npy", mmap_mode="r").shape[1:3]
        self.info = DatasetInfo(
            repo_id=f"npy/{self.root.name}", root=str(self.root), revision=None, codebase_version="npy", fps=5.0,
            cameras=("cam",), camera_storage={"cam": "image"}, episodes=episodes,
            header_fingerprint=fingerprint({"format": "npy"}),
            episode_fingerprints=tuple(fingerprint([e.start, e.length]) for e in episodes),
            frame_shapes={"cam": (int(height), int(width))}, episode_files=tuple({"cam": "frames.npy"} for _ in episodes),
        )  # fmt: skip

    def check_files(self) -> None:
        if not (self.root / "frames.npy").is_file():
            raise SourceError(f"{self.root / 'frames.npy'} is missing")

    def check_episode(self, episode: int) -> None:
        """One array: nothing per episode."""

    def _decode(self, camera: str, episode: Episode, first: int, stop: int, what: str) -> np.ndarray:
        return np.load(self.root / "frames.npy", mmap_mode="r")[episode.start + first : episode.start + stop].copy()

    def column(self, name: str) -> np.ndarray:
        return np.load(self.root / f"{name}s.npy").astype(np.float64)

    def _row_values(self, episode: Episode, position: int) -> dict:
        return {"index": episode.start + position, "episode_index": episode.index, "frame_index": position,
                "task": episode.tasks[0], "action": self.column("action")[episode.start + position]}  # fmt: skip

    def stats(self, column: str) -> dict[str, np.ndarray]:
        values = self.column(column)
        return {"min": values.min(0), "max": values.max(0)}


def is_numpy_folder(root: Path) -> bool:
    return (root / "episodes.json").is_file()


def write_numpy_folder(root: Path, lengths: list[int]) -> Path:
    from tests.helpers import v2_frame

    root.mkdir(parents=True)
    frames = [v2_frame(e, f, (48, 64)) for e, n in enumerate(lengths) for f in range(n)]
    np.save(root / "frames.npy", np.stack(frames))
    np.save(root / "actions.npy", np.random.default_rng(0).uniform(-1, 1, (len(frames), 7)).astype(np.float32))
    (root / "episodes.json").write_text(json.dumps(lengths))
    return root


@pytest.fixture
def numpy_format(monkeypatch):
    """The made-up format registered for one test, and gone after it."""
    monkeypatch.setattr(formats, "_FORMATS", dict(formats._FORMATS))
    return register_source_format("npy", is_numpy_folder, NumpyFolder)


def _v3(root: Path) -> Path:
    from featcache.sample import write_sample_dataset

    return write_sample_dataset(root, lengths=LENGTHS, cameras=CAMERAS, image_size=(48, 64))


WRITERS = {
    "lerobot-v3.0": _v3,
    "lerobot-v2.1": lambda root: write_v2_dataset(root, "v2.1", LENGTHS, CAMERAS),
    "lerobot-v2.0": lambda root: write_v2_dataset(root, "v2.0", LENGTHS, CAMERAS),
    "rlds": lambda root: write_rlds_dataset(root, [LENGTHS[:2], LENGTHS[2:]]),
    "npy": lambda root: write_numpy_folder(root, LENGTHS),
}


@pytest.fixture(scope="module")
def folders(tmp_path_factory) -> dict[str, Path]:
    made: dict[str, Path] = {}

    def folder(name: str) -> Path:
        if name not in made:
            made[name] = WRITERS[name](tmp_path_factory.mktemp("contract") / name)
        return made[name]

    return folder


@pytest.fixture(params=list(WRITERS))
def source(request, folders) -> FrameSource:
    if request.param == "npy":
        request.getfixturevalue("numpy_format")
    return open_source(SourceSpec(root=str(folders(request.param))))


def test_the_declared_members(source):
    assert isinstance(source, FrameSource)
    assert source.root == Path(source.info.root) and source.spec.root is not None
    assert isinstance(source.lerobot_reads, bool) and source.lerobot_reads == (source.info.codebase_version == "v3.0")
    again = open_source(source.spec)  # what a worker reopens
    assert type(again) is type(source) and again.info == source.info
    source.fetch()  # a local folder: nothing to do
    source.check_files()
    for episode in source.info.episodes:
        source.check_episode(episode.index)
    assert [e.length for e in source.info.episodes] == LENGTHS and source.info.num_frames == sum(LENGTHS)
    assert len(source.info.episode_files) == len(LENGTHS)
    assert all(set(source.info.cameras) <= set(files) for files in source.info.episode_files)


def test_frames_of_every_camera_have_the_declared_shape_and_runs_agree(source):
    for camera in source.info.cameras:
        episode = source.info.episodes[2]
        whole = source.frames(camera, episode, 0, episode.length)
        assert whole.dtype == np.uint8 and whole.shape == (episode.length, *source.frame_shape(camera), 3)
        assert np.array_equal(source.frames(camera, episode, 1, 3), whole[1:3])


@pytest.mark.parametrize("first, stop", [(-1, 2), (0, 5), (2, 2), (3, 1)])
def test_a_frame_range_outside_its_episode_is_one_line(source, first, stop):
    episode = source.info.episodes[2]  # 4 frames
    with pytest.raises(SourceError, match=rf"^episode 2 has 4 frames; asked for \[{first}, {stop}\)$"):
        source.frames(source.info.cameras[0], episode, first, stop)


def test_rows_name_their_frame_task_action_and_image(source):
    camera = source.info.cameras[-1]
    actions = source.column("action")
    assert actions.shape == (sum(LENGTHS), 7) and actions.dtype == np.float64
    for index in (0, 6, sum(LENGTHS) - 1):
        row = source.row(index, camera)
        episode = source.info.episode_of(index)
        assert (row["index"], row["episode_index"], row["frame_index"]) == (index, episode.index, index - episode.start)
        assert isinstance(row["task"], str) and row["task"]
        assert np.allclose(np.asarray(row["action"], dtype=np.float64), actions[index], atol=1e-6)
        expected = source.frames(camera, episode, index - episode.start, index - episode.start + 1)[0]
        assert np.array_equal(row[camera], expected)
    for index in (-1, sum(LENGTHS)):
        with pytest.raises(SourceError, match=rf"no frame {index} \(the dataset has {sum(LENGTHS)}\)"):
            source.row(index, camera)


def test_action_statistics_have_a_low_and_high_per_dimension(source):
    # Recorded statistics are the dataset's word (the v2.0 writer's stats.json is its first episode's), so only
    # their shape is the contract's.
    stats = source.stats("action")
    low, high = np.ravel(stats["min"]), np.ravel(stats["max"])
    assert low.shape == high.shape == (7,) and np.all(low <= high)


def test_a_folder_named_for_a_format_it_is_not_is_refused_by_that_format(folders):
    with pytest.raises(SourceError, match="is not an RLDS folder"):
        open_source(SourceSpec(root=str(folders("lerobot-v2.1")), format="rlds"))
    with pytest.raises(SourceError, match="unknown dataset format 'nope'; featcache reads: lerobot, rlds"):
        open_source(SourceSpec(root=str(folders("rlds")), format="nope"))


def test_a_registered_format_is_extracted_and_verified_with_nothing_else_changed(numpy_format, folders, tiny_teacher,
                                                                                 tmp_path):  # fmt: skip
    from featcache.runner import ExtractOptions, extract
    from featcache.store import open_store
    from featcache.arrays import FEATURES
    from featcache.verify import verify_store

    root = folders("npy")
    summary = extract(SourceSpec(root=str(root)), tiny_teacher, ExtractOptions(out=str(tmp_path / "s.zarr"),
                                                                               frames_per_shard=4, progress=False))
    assert summary.frames == sum(LENGTHS)
    store = open_store(tmp_path / "s.zarr")
    assert store.provenance.dataset.repo_id == "npy/npy" and store.is_complete
    assert verify_store(tmp_path / "s.zarr", recompute=2, array=FEATURES).ok  # reopens the folder by its format


def test_the_sources_import_nothing_of_the_store(folders):
    import subprocess
    import sys

    root = folders("lerobot-v2.1")
    code = ("import sys; from featcache.sources import SourceSpec, open_source; from featcache.sources import content; "
            f"open_source(SourceSpec(root={str(root)!r})).check_files(); "
            "print(sorted(m for m in sys.modules if m.startswith('featcache.store')))")  # fmt: skip
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "[]"
