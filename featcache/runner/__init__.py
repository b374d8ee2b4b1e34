"""Scheduling extraction work: plan one task per shard, execute in-process or on dask.distributed, summarise."""

from featcache.options import ExtractOptions
from featcache.runner.executors import DaskExecutor, Executor, InProcess
from featcache.runner.run import ExtractFailed, ExtractSummary, extract, store_layout, wanted_provenance
from featcache.runner.task import ExtractJob, ShardReceipt, run_unit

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
    "run_unit",
    "store_layout",
    "wanted_provenance",
]
