"""The feature store: a versioned Zarr v3 layout (docs/store-format.md), its writer, its reader and its lifecycle.

Imports neither torch nor dask, so training code can read stores with nothing else of featcache.
"""

from featcache.store.layout import FORMAT_VERSION, StoreLayout, lock_path, rebuild_path
from featcache.store.lifecycle import (
    VERIFY_LEVELS,
    PreparedStore,
    clean_leftovers,
    create_store,
    open_existing_store,
    prepare_store,
    swap_in,
    unverified_shards,
)
from featcache.store.lock import StoreLock
from featcache.store.provenance import (
    DatasetState,
    DatasetVersion,
    Provenance,
    Published,
    QuarantineEntry,
    TeacherIdentity,
    merge_quarantine,
)
from featcache.store.reader import Completeness, FeatureStore, open_store
from featcache.store.records import ShardRecord, VerifiedRecord
from featcache.store.writer import StoreWriter

__all__ = [
    "FORMAT_VERSION",
    "VERIFY_LEVELS",
    "Completeness",
    "DatasetState",
    "DatasetVersion",
    "FeatureStore",
    "PreparedStore",
    "Provenance",
    "Published",
    "QuarantineEntry",
    "ShardRecord",
    "StoreLayout",
    "StoreLock",
    "StoreWriter",
    "TeacherIdentity",
    "VerifiedRecord",
    "clean_leftovers",
    "create_store",
    "lock_path",
    "merge_quarantine",
    "open_existing_store",
    "open_store",
    "prepare_store",
    "rebuild_path",
    "swap_in",
    "unverified_shards",
]
