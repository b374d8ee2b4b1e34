"""The feature store: a versioned Zarr v3 layout (docs/store-format.md), each array's records (``book``), its
writer, its reader, the plan of what a run does to it, its lifecycle and the swap of a replacement.

Imports neither torch nor dask, and of featcache only the array kinds (``featcache.arrays``) and their encodings
(``featcache.encodings``), its errors, its file helpers and its fingerprints, so training code reads stores without
the extraction side. Each name is loaded from its submodule on first use: importing one module of the package (its
layout, its records) loads no other.
"""

from featcache.lazy import lazy_exports

_EXPORTS = {
    "FORMAT_VERSION": "layout",
    "StoreLayout": "layout",
    "lock_path": "layout",
    "rebuild_path": "layout",
    "Completeness": "book",
    "ShardBook": "book",
    "PreparedStore": "lifecycle",
    "clean_leftovers": "lifecycle",
    "create_store": "lifecycle",
    "survey_store": "lifecycle",
    "open_existing_store": "lifecycle",
    "prepare_store": "lifecycle",
    "publish_and_swap": "lifecycle",
    "recorded_sources": "lifecycle",
    "StoreLock": "lock",
    "require_lock": "lock",
    "Action": "plan",
    "StorePlan": "plan",
    "plan_store": "plan",
    "DatasetState": "provenance",
    "DatasetVersion": "provenance",
    "Provenance": "provenance",
    "Published": "provenance",
    "QuarantineEntry": "provenance",
    "TeacherIdentity": "provenance",
    "merge_quarantine": "provenance",
    "FeatureStore": "reader",
    "open_store": "reader",
    "VERIFY_LEVELS": "records",
    "ShardRecord": "records",
    "VerifiedRecord": "records",
    "StoreWriter": "writer",
    "carry_other_arrays": "swap",
    "recover_swap": "swap",
    "swap_in": "swap",
}

__getattr__, __all__ = lazy_exports(__name__, _EXPORTS)
