"""Scheduling extraction work: plan one task per shard, execute in-process or on dask.distributed, summarise."""

from featcache.options import ExtractOptions
from featcache.runner.executors import DaskExecutor, Executor, InProcess
from featcache.runner.plan import ExtractJob, ShardReceipt
from featcache.runner.run import ExtractFailed, ExtractSummary, extract, store_layout, wanted_provenance

__all__ = [
    "DaskExecutor",
    "Executor",
    "ExtractFailed",
    "ExtractJob",
    "ExtractOptions",
    "ExtractSummary",
    "InProcess",
    "ShardReceipt",
    "extract",
    "store_layout",
    "wanted_provenance",
]
