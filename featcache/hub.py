"""The Hugging Face hub as a user meets it through featcache: every failure of a download becomes one line that names
the repo and says what to do. huggingface_hub and lerobot do the talking; this module only reads their errors.
"""

from __future__ import annotations

import logging
import shlex
from collections.abc import Iterator
from pathlib import Path, PurePosixPath
from typing import Literal
from urllib.parse import urlparse

import httpx
from huggingface_hub import constants
from huggingface_hub.errors import (
    GatedRepoError,
    HfHubHTTPError,
    LocalEntryNotFoundError,
    OfflineModeIsEnabled,
    RemoteEntryNotFoundError,
    RepositoryNotFoundError,
    RevisionNotFoundError,
    RevisionResolutionError,
)

__all__ = ["RepoType", "download_command", "explain", "one_line", "repo_page", "route_hub_logs"]

RepoType = Literal["dataset", "model"]

_LOGIN = "log in with `hf auth login` (or set HF_TOKEN)"


def route_hub_logs() -> None:
    """huggingface_hub's messages (its retries, say) through featcache's log handler alone, once each: the library
    installs a handler of its own on import, which printed every message a second time, as text beside JSON."""
    from huggingface_hub.utils import logging as hub_logging

    library = hub_logging.get_logger()
    library.handlers.clear()
    library.propagate = True
    library.setLevel(logging.WARNING)


def repo_page(repo_id: str, repo_type: RepoType) -> str:
    """The repo's page on the hub in use (``HF_ENDPOINT``), where its licence is accepted."""
    return f"{constants.ENDPOINT}/{'datasets/' if repo_type == 'dataset' else ''}{repo_id}"


def download_command(
    repo_id: str,
    repo_type: RepoType,
    revision: str | None = None,
    filename: str | None = None,
    cache_dir: str | Path | None = None,
) -> str:
    """The ``hf download`` command that puts what featcache reads where featcache looks for it."""
    words = ["hf", "download", repo_id, *([filename] if filename else [])]
    if repo_type == "dataset":
        words += ["--repo-type", "dataset"]
    if revision:
        words += ["--revision", revision]
    if cache_dir is not None:
        words += ["--cache-dir", str(cache_dir)]
    return shlex.join(words)


def one_line(err: BaseException) -> str:
    """``err``'s message on one line: the hub's and lerobot's messages span several."""
    return " ".join(str(err).split()) or type(err).__name__


def _causes(err: BaseException) -> Iterator[BaseException]:
    """``err`` and what it was raised from: huggingface_hub wraps the HTTP error in a cache-lookup error."""
    seen: set[int] = set()
    current: BaseException | None = err
    while current is not None and id(current) not in seen:
        seen.add(id(current))
        yield current
        current = current.__cause__ or current.__context__


def explain(err: BaseException, repo_id: str, repo_type: RepoType, label: str, download: str) -> str | None:
    """One line saying why ``label`` (e.g. "dataset lerobot/libero") could not be had and what to do, or ``None`` where
    ``err`` is no hub or transfer failure. ``download``: the command that fills the cache by hand."""
    causes = list(_causes(err))

    def first(kind: type[BaseException] | tuple[type[BaseException], ...]) -> BaseException | None:
        return next((cause for cause in causes if isinstance(cause, kind)), None)

    # GatedRepoError is a RepositoryNotFoundError: ask about it first.
    if first(GatedRepoError):
        return (
            f"{label} is gated: accept its licence at {repo_page(repo_id, repo_type)} with your hub account, "
            f"then {_LOGIN} on this machine"
        )
    if first(RepositoryNotFoundError):
        return (
            f"{label} is not on the hub ({constants.ENDPOINT}), or is private: check the name, or {_LOGIN} "
            "with an account that can read it"
        )
    if first(RevisionNotFoundError):
        return f"{label} does not exist on the hub: give a branch, tag or commit that the repo has (--revision)"
    missing = first(RemoteEntryNotFoundError)
    if isinstance(missing, RemoteEntryNotFoundError):
        name = PurePosixPath(urlparse(str(missing.response.url)).path).name
        return f"{label} has no file {name} on the hub"
    if constants.is_offline_mode() and first((OfflineModeIsEnabled, LocalEntryNotFoundError, RevisionResolutionError)):
        return (
            f"{label} is not (completely) in the cache and HF_HUB_OFFLINE=1 forbids downloading it: "
            f"run `{download}` while online, or run once without HF_HUB_OFFLINE"
        )
    answered = first(HfHubHTTPError)
    response = answered.response if isinstance(answered, HfHubHTTPError) else None
    status = response.status_code if response is not None else None
    if status in (401, 403):
        return f"the hub refused access to {label} ({status}): {_LOGIN} with a token that can read it"
    if status == 429:
        return f"the hub is rate-limiting requests for {label} (429): wait a while, then run again"
    if status is not None and status >= 500:
        return (
            f"the hub failed on {label} ({status}): try again later; files already downloaded are kept, "
            "and with all of them cached HF_HUB_OFFLINE=1 needs no hub"
        )
    if first((httpx.ConnectError, httpx.ConnectTimeout)):
        return (
            f"cannot reach the hub at {constants.ENDPOINT} for {label}, and it is not in the cache: check the "
            f"connection and HF_ENDPOINT; once the cache is filled (`{download}`), HF_HUB_OFFLINE=1 needs no hub"
        )
    broken = first(httpx.TransportError)
    if broken is not None or any("Consistency check failed" in str(cause) for cause in causes):
        cause = one_line(broken) if broken is not None else "the file arrived incomplete"
        return (
            f"the download of {label} from {constants.ENDPOINT} broke off ({cause}): run again; "
            "only complete files are kept, and what is cached is not fetched again"
        )
    if first(LocalEntryNotFoundError):
        return (
            f"{label} could not be fetched from {constants.ENDPOINT} and is not in the cache: check the connection, "
            f"or fetch it with `{download}`"
        )
    return None
