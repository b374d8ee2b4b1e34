"""glad-featcache: an offline cache of teacher targets for GLaD distillation (any kind of ``featcache.arrays``: a
geometry teacher's pooled patch features, latent-action codes), extracted once into a Zarr store beside the dataset.

The names below are featcache's public surface: what code outside featcache (``glad_train``) imports, from here.
Each is loaded from its module on first use, so importing ``featcache`` imports nothing heavy.
"""

from featcache.lazy import lazy_exports

__version__ = "0.1.0"

_EXPORTS = {
    # array kinds
    "ARRAY_KINDS": "arrays",
    "FEATURES": "arrays",
    "LATENT_ACTIONS": "arrays",
    "ArrayKind": "arrays",
    "array_kind": "arrays",
    # stores
    "FeatureStore": "store",
    "open_store": "store",
    "recorded_sources": "store",
    "DATASET_FILES": "store.layout",
    # datasets
    "DatasetInfo": "sources",
    "FrameSource": "sources",
    "SourceSpec": "sources",
    "open_source": "sources",
    "content_check": "sources.content",
    # frames, and the part of one a teacher sees
    "resize_lanczos": "images",
    "to_rgb": "images",
    "PREPROCESSINGS": "crop",
    "seen_rows_of": "crop",
    # command lines built from dataclasses, their errors as exit codes
    "choices_of": "cli_options",
    "click_options": "cli_options",
    "log_format_option": "cli_options",
    "reported": "cli_options",
    "type_hints": "cli_options",
    # files, logs, lazy packages
    "checksum_file": "fsutil",
    "fsync_path": "fsutil",
    "now": "fsutil",
    "write_json_atomic": "fsutil",
    "configure_logging": "logs",
    "lazy_exports": "lazy",
    # errors
    "BadInputError": "errors",
    "FeatcacheError": "errors",
    "MissingArrayError": "errors",
    "MissingRowsError": "errors",
    "listed": "errors",
}

__getattr__, _names = lazy_exports(__name__, _EXPORTS)
__all__ = ["__version__", *_names]
