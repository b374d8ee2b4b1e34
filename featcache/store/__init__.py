"""The feature store: a versioned Zarr v3 layout (docs/store-format.md), its writer, its reader and its lifecycle.

Imports neither torch nor dask, and of featcache only the array kinds (``featcache.arrays``), its errors and its
fingerprints, so training code reads stores without the extraction side. Each name is loaded from its submodule on first use:
importing one module of the package (its layout, its records) loads no other.
"""

from featcache.lazy import lazy_exports

_EXPORTS = {
    "FORMAT_VERSION": "layout",
    "StoreLayout": "layout",
    "lock_path": "layout",
    "rebuild_path": "layout",
    "PreparedStore": "lifecycle",
    "carry_other_arrays": "lifecycle",
    "clean_leftovers": "lifecycle",
    "create_store": "lifecycle",
    "open_existing_store": "lifecycle",
    "prepare_store": "lifecycle",
    "recorded_sources": "lifecycle",
    "recover_swap": "lifecycle",
    "swap_in": "lifecycle",
    "unverified_shards": "lifecycle",
    "StoreLock": "lock",
    "DatasetState": "provenance",
    "DatasetVersion": "provenance",
    "Provenance": "provenance",
    "Published": "provenance",
    "QuarantineEntry": "provenance",
    "TeacherIdentity": "provenance",
    "merge_quarantine": "provenance",
    "Completeness": "reader",
    "FeatureStore": "reader",
    "open_store": "reader",
    "VERIFY_LEVELS": "records",
    "ShardRecord": "records",
    "VerifiedRecord": "records",
    "StoreWriter": "writer",
}

__getattr__, __all__ = lazy_exports(__name__, _EXPORTS)
