"""A store's provenance, typed: parsed once when a store is opened, compared by one ``identity()``.

Each array of a store (``features``, ``latent_actions``) has its own ``Provenance``: its teacher, the dataset state
it was made from, its layout, its publication and quarantine. The root attribute ``featcache`` holds them as
``{"format", "format_version", "arrays": {name: Provenance.to_dict()}}`` (docs/store-format.md). Version 1 and 2
stores held one provenance, of their features, as the attribute itself; they are read as they are, and what version
1 lacked (``store_id``) is ``None``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from typing import Any

from featcache.arrays import ARRAY_KINDS, FEATURES
from featcache.errors import StoreError
from featcache.spec import fingerprint
from featcache.store.layout import FORMAT_NAME, FORMAT_VERSION, READABLE_VERSIONS, StoreLayout

__all__ = [
    "DatasetState",
    "DatasetVersion",
    "OpaqueArray",
    "Provenance",
    "Published",
    "QuarantineEntry",
    "TeacherIdentity",
    "known_arrays",
    "merge_quarantine",
    "parse_store_attribute",
    "store_attribute",
]

# Fields of ``TeacherIdentity`` and ``StoreLayout`` that decide what every row holds. Where a weights file moved,
# the dataset folder was renamed or the software is newer, the rows are still the same; the dataset's own content
# is compared apart, by fingerprint, since a grown dataset extends its store. Besides these, every parameter a
# teacher records of itself (``TeacherIdentity.params``) is part of the identity.
_TEACHER_IDENTITY = ("name", "config", "weights_sha256", "random_init_seed")
_LAYOUT_IDENTITY = ("array", "cameras", "row_shape", "dtype", "frames_per_shard", "compressor")


def _plain(value: Any) -> Any:
    # JSON round trips turn tuples into lists; compare what a store would hold.
    return json.loads(json.dumps(value, sort_keys=True, default=str))


@dataclass(frozen=True)
class TeacherIdentity:
    """What made an array's rows: the teacher, its weights, and its own parameters (``params``: whatever its recipe
    records, e.g. VGGT's layer, grid, window, preprocessing and precision; the LAM's window), kept as a whole."""

    name: str
    config: dict[str, Any]
    weights: str | None = None  # where the weights were loaded from: informative only
    weights_sha256: str | None = None
    random_init_seed: int | None = None
    params: dict[str, Any] = field(default_factory=dict)

    @property
    def real_teacher(self) -> bool:
        """False for random weights: never train a real student on them."""
        return self.random_init_seed is None

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TeacherIdentity:
        """From a teacher's ``provenance()`` or a stored entry: its own parameters stored beside the common fields."""
        common = {"name", "config", "weights", "weights_sha256", "random_init_seed"}
        # A parameter recorded as None is one the teacher does not have (stores before version 3.1 recorded VGGT's
        # layer and grid as None for the latent action model).
        params = {k: _plain(v) for k, v in data.items() if k not in common | {"real_teacher"} and v is not None}
        return cls(**{k: data[k] for k in common if k in data}, params=params)

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "config": self.config,
            "weights": self.weights,
            "weights_sha256": self.weights_sha256,
            "random_init_seed": self.random_init_seed,
            "real_teacher": self.real_teacher,
        } | self.params


@dataclass(frozen=True)
class DatasetVersion:
    """The dataset as it was at one moment: its first ``num_episodes`` episodes."""

    num_episodes: int
    num_frames: int
    fingerprint: str


@dataclass(frozen=True)
class DatasetState:
    repo_id: str
    root: str
    revision: str | None
    codebase_version: str
    fps: float
    num_episodes: int
    num_frames: int
    fingerprint: str
    camera_storage: dict[str, str] = field(default_factory=dict)
    history: tuple[DatasetVersion, ...] = ()  # earlier states the store grew from, oldest first

    @property
    def version(self) -> DatasetVersion:
        return DatasetVersion(self.num_episodes, self.num_frames, self.fingerprint)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DatasetState:
        known = {k: data[k] for k in cls.__dataclass_fields__ if k in data}
        history = tuple(DatasetVersion(**h) for h in data.get("history", ()))
        return cls(**(known | {"history": history}))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self) | {"history": [asdict(h) for h in self.history]}

    def grown_to(self, newer: DatasetState) -> DatasetState:
        """``newer`` (the same dataset with episodes appended), remembering this state in its history."""
        return replace(newer, history=(*self.history, self.version))


@dataclass(frozen=True)
class Published:
    """What readers are served. ``checks``: per camera, digests of what a reader trusts besides the shards, taken at
    publication (``metadata_checks``): the array's metadata (but its shape, which growth changes) and the published
    rows' episode and frame indices. ``None`` in stores published before they were recorded."""

    num_frames: int
    num_episodes: int
    fingerprint: str
    published_at: str
    checks: dict[str, dict[str, str]] | None = None


@dataclass(frozen=True)
class QuarantineEntry:
    """An episode of one camera left out on purpose (``--on-error skip-episode``); its rows are never served."""

    camera: str
    episode: int
    error: str


def merge_quarantine(*lists: tuple[QuarantineEntry, ...] | list[QuarantineEntry]) -> tuple[QuarantineEntry, ...]:
    """Every entry of every list, one per (camera, episode), the first one's error kept: quarantine is only added to."""
    merged: dict[tuple[str, int], QuarantineEntry] = {}
    for entries in lists:
        for entry in entries:
            merged.setdefault((entry.camera, entry.episode), entry)
    return tuple(sorted(merged.values(), key=lambda q: (q.camera, q.episode)))


@dataclass(frozen=True)
class Provenance:
    teacher: TeacherIdentity
    dataset: DatasetState
    layout: StoreLayout
    software: dict[str, str]
    created_at: str
    store_id: str | None = None  # a new id for every store created (None in version 1 stores)
    format_version: int = FORMAT_VERSION
    published: Published | None = None
    quarantine: tuple[QuarantineEntry, ...] = ()

    @property
    def cameras(self) -> tuple[str, ...]:
        return self.layout.cameras

    @classmethod
    def from_dict(cls, data: Any, where: str = "store") -> Provenance:
        """Parse a stored provenance, refusing what is not one or what this featcache cannot read."""
        if not isinstance(data, dict) or data.get("format") != FORMAT_NAME:
            raise StoreError(f"{where} is a Zarr store but not a featcache store")
        if "digest" in data and data["digest"] != provenance_digest(data):
            raise StoreError(f"{where}: its provenance is damaged (zarr.json's entry differs from its digest); "
                             "rebuild the store (--overwrite, or featcache run --rebuild)")  # fmt: skip
        version = data.get("format_version")
        if version not in READABLE_VERSIONS:
            readable = " and ".join(str(v) for v in READABLE_VERSIONS)
            raise StoreError(f"{where} has format version {version}; this featcache reads versions {readable}")
        try:
            published = data.get("published")
            return cls(
                teacher=TeacherIdentity.from_dict(data["teacher"]),
                dataset=DatasetState.from_dict(data["dataset"]),
                layout=StoreLayout.from_dict(data["layout"]),
                software=dict(data.get("software", {})),
                created_at=data.get("created_at", ""),
                store_id=data.get("store_id"),
                format_version=version,
                published=Published(**published) if published else None,
                quarantine=tuple(QuarantineEntry(**q) for q in data.get("quarantine") or ()),
            )
        except (KeyError, TypeError) as err:
            raise StoreError(f"{where}: its provenance is damaged ({type(err).__name__}: {err})") from None

    def to_dict(self) -> dict[str, Any]:
        """The stored form; ``store_attribute`` adds its ``digest``."""
        return {
            "format": FORMAT_NAME,
            "format_version": self.format_version,
            "store_id": self.store_id,
            "teacher": self.teacher.to_dict(),
            "dataset": self.dataset.to_dict(),
            "layout": self.layout.to_dict(),
            "software": dict(self.software),
            "created_at": self.created_at,
            "published": asdict(self.published) if self.published else None,
            "quarantine": [asdict(q) for q in self.quarantine],
        }

    def identity(self) -> dict[str, Any]:
        """The fields that decide what every row holds, by dotted name (``teacher.grid``, ``layout.compressor``)."""
        teacher, layout = self.teacher.to_dict(), self.layout.to_dict()
        return (
            {f"teacher.{k}": _plain(teacher[k]) for k in _TEACHER_IDENTITY}
            | {f"teacher.{k}": _plain(v) for k, v in sorted(self.teacher.params.items())}
            | {f"layout.{k}": _plain(layout[k]) for k in _LAYOUT_IDENTITY}
        )

    def identity_differences(self, wanted: Provenance) -> list[str]:
        """``"field: store has X, asked for Y"`` for each identity field that differs (a parameter only one side
        records differs too: "not recorded")."""
        mine, theirs = self.identity(), wanted.identity()
        absent = "not recorded"
        return [
            f"{name}: store has {mine.get(name, absent)!r}, asked for {theirs.get(name, absent)!r}"
            for name in dict.fromkeys([*mine, *theirs])
            if mine.get(name, absent) != theirs.get(name, absent)
        ]


@dataclass(frozen=True)
class OpaqueArray:
    """An array of a kind this featcache does not know (written by a newer one): kept as it is, never read or written
    here, and carried along when the store's attribute or the store itself is rewritten."""

    name: str
    entry: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return self.entry


def parse_store_attribute(data: Any, where: str = "store") -> dict[str, Provenance | OpaqueArray]:
    """The provenance of each array of a store, from its root ``featcache`` attribute (any readable version); an
    array of an unknown kind as an ``OpaqueArray``."""
    if not isinstance(data, dict) or data.get("format") != FORMAT_NAME:
        raise StoreError(f"{where} is a Zarr store but not a featcache store")
    if "arrays" not in data:  # versions 1 and 2: the attribute is the features' provenance
        return {FEATURES: Provenance.from_dict(data, where)}
    arrays = data["arrays"]
    if not isinstance(arrays, dict) or not arrays or not all(isinstance(e, dict) for e in arrays.values()):
        raise StoreError(f"{where}: its provenance is damaged (arrays {sorted(arrays) if isinstance(arrays, dict) else arrays!r})")
    return {
        name: Provenance.from_dict(entry, f"{where} ({name})") if name in ARRAY_KINDS else OpaqueArray(name, entry)
        for name, entry in arrays.items()
    }


def known_arrays(arrays: dict[str, Provenance | OpaqueArray]) -> dict[str, Provenance]:
    return {name: p for name, p in arrays.items() if isinstance(p, Provenance)}


def provenance_digest(entry: dict[str, Any]) -> str:
    """The digest of a stored provenance entry, but its own ``digest``: one flipped bit anywhere in it is seen."""
    return fingerprint({k: v for k, v in entry.items() if k != "digest"})


def _with_digest(entry: dict[str, Any]) -> dict[str, Any]:
    return entry | {"digest": provenance_digest(entry)}


def store_attribute(arrays: dict[str, Provenance | OpaqueArray]) -> dict[str, Any]:
    """The root ``featcache`` attribute of a store holding ``arrays``: always the current version (opaque arrays'
    entries as they were), each known array's entry with its digest."""
    return {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "arrays": {
            name: _with_digest(replace(p, format_version=FORMAT_VERSION).to_dict()) if isinstance(p, Provenance)
            else p.to_dict()
            for name, p in sorted(arrays.items())
        },
    }  # fmt: skip
