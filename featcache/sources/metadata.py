"""A LeRobot v3.0 dataset's metadata, read with pyarrow from the files lerobot writes: ``meta/info.json`` and
``meta/episodes/chunk-*/file-*.parquet`` (the ``stats/`` columns left out), as lerobot's own
``LeRobotDatasetMetadata`` reads them.

Why not lerobot's class: importing lerobot imports torch, datasets and transformers, 3-4 s on this machine, paid by
every ``featcache run`` with nothing to do and by every worker process. The rows are the same as lerobot's
(``tests/sources/test_metadata.py`` compares them, and the fingerprints made of them, on real datasets). Hub
datasets are still downloaded by lerobot; their cached copy is then read here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from featcache.errors import SourceError

__all__ = ["DatasetMetadata"]

EPISODES_DIR = Path("meta") / "episodes"
REQUIRED_INFO = ("codebase_version", "fps", "features", "data_path", "video_path")


@dataclass(frozen=True)
class DatasetMetadata:
    root: Path
    info: dict[str, Any]
    episodes: tuple[dict[str, Any], ...] = field(repr=False)  # one row per episode, by episode_index

    @classmethod
    def read(cls, root: Path, info: dict[str, Any]) -> DatasetMetadata:
        """``info`` is ``meta/info.json``, already checked to be a v3.0 dataset's."""
        missing = [key for key in REQUIRED_INFO if key not in info]
        if missing:
            raise SourceError(f"{root / 'meta' / 'info.json'} lacks {', '.join(missing)}: not a LeRobot v3.0 dataset's")
        paths = sorted((root / EPISODES_DIR).glob("*/*.parquet"))
        if not paths:
            return cls(root, info, ())
        try:
            table = pa.concat_tables([pq.read_table(path) for path in paths], promote_options="default")
        except Exception as err:  # pyarrow's errors for corrupt files vary by what is broken
            # pyarrow's messages span lines (thrift's, then its own): one line, as every error here.
            detail = " ".join(str(err).split())
            raise SourceError(f"cannot read LeRobot dataset {root}: its episode metadata: {detail}") from None
        kept = [name for name in table.column_names if not name.startswith("stats/")]
        rows = table.select(kept).to_pandas().sort_values("episode_index").to_dict("records")
        return cls(root, info, tuple(rows))

    @property
    def features(self) -> dict[str, dict[str, Any]]:
        return self.info["features"]

    @property
    def fps(self) -> float:
        return float(self.info["fps"])

    @property
    def codebase_version(self) -> str:
        return str(self.info["codebase_version"])

    @property
    def camera_keys(self) -> list[str]:
        return [key for key, feature in self.features.items() if feature["dtype"] in ("video", "image")]

    @property
    def video_keys(self) -> list[str]:
        return [key for key, feature in self.features.items() if feature["dtype"] == "video"]

    def _episode(self, index: int) -> dict[str, Any]:
        if not 0 <= index < len(self.episodes):
            raise SourceError(f"{self.root}: no episode {index} (the dataset has {len(self.episodes)})")
        return self.episodes[index]

    def data_file(self, episode: int) -> Path:
        """The parquet file holding ``episode``'s rows, relative to the root."""
        row = self._episode(episode)
        return Path(self.info["data_path"].format(chunk_index=row["data/chunk_index"], file_index=row["data/file_index"]))

    def video_file(self, episode: int, camera: str) -> Path:
        """The video file holding ``episode``'s frames of ``camera``, relative to the root."""
        row = self._episode(episode)
        return Path(
            self.info["video_path"].format(
                video_key=camera,
                chunk_index=row[f"videos/{camera}/chunk_index"],
                file_index=row[f"videos/{camera}/file_index"],
            )
        )
