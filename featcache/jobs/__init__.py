"""Scheduled jobs: a TOML spec per store, run under the store's lock (``featcache run``)."""

from featcache.jobs.run import EXIT_CODES, JobFailed, JobResult, run_job, status_of
from featcache.jobs.spec import JobSpec, load_job_spec

__all__ = ["EXIT_CODES", "JobFailed", "JobResult", "JobSpec", "load_job_spec", "run_job", "status_of"]
