"""A LeRobot dataset on the Hugging Face hub: its revision pinned to a commit, its files downloaded into lerobot's cache
through lerobot's own code (v3.0) or huggingface_hub (v2.x, which lerobot refuses), every failure one line
(``featcache.hub``). The only module of featcache's sources that imports lerobot."""

from __future__ import annotations

import re
from pathlib import Path

from featcache.errors import SourceError
from featcache.sources.lerobot.metadata import SUPPORTED_VERSION, VERSION

__all__ = ["download_pattern", "failure", "fetch_with_lerobot", "has_local_copy", "hub_download", "hub_metadata",
           "pin_revision"]


def hub_cache() -> Path:
    """Where lerobot keeps hub datasets: ``$HF_LEROBOT_HOME/hub``, a Hugging Face cache of its own."""
    from lerobot.utils import constants

    return constants.HF_LEROBOT_HUB_CACHE


def has_local_copy(repo_id: str) -> bool:
    """Whether lerobot reads ``repo_id`` from ``$HF_LEROBOT_HOME/<repo_id>`` (a dataset recorded or converted there)
    instead of the hub: then there is no hub revision to pin."""
    from lerobot.datasets.utils import has_legacy_hub_download_metadata
    from lerobot.utils import constants

    local = constants.HF_LEROBOT_HOME / repo_id
    return (local / "meta" / "info.json").is_file() and not has_legacy_hub_download_metadata(local)


def pin_revision(repo_id: str, revision: str | None) -> str:
    """The commit that ``revision`` of a hub dataset names now. Without one, lerobot's own choice: the newest
    ``v3.x`` version tag. Where the hub cannot be asked (``HF_HUB_OFFLINE=1``), the commit the cache recorded for
    that name; lerobot's tag lookup needs the hub, so offline the default is the ``v3.0`` tag itself."""
    from huggingface_hub import HfApi, constants
    from lerobot.datasets.utils import is_valid_version

    from featcache.hub import route_hub_logs

    route_hub_logs()
    wanted = revision or SUPPORTED_VERSION
    if is_valid_version(wanted) and not constants.is_offline_mode():
        wanted = _version_tag(repo_id, wanted)
    try:
        return HfApi().resolve_revision(repo_id, repo_type="dataset", revision=wanted, cache_dir=hub_cache()).resolved
    except Exception as err:  # the hub's errors are many; the user needs one line
        raise failure(err, repo_id, wanted) from err


def hub_metadata(repo_id: str, revision: str | None) -> Path:
    """The folder of a hub dataset's metadata at ``revision``, downloaded into lerobot's cache (once): by lerobot
    for a v3.0 dataset, by huggingface_hub for a v2.x one (which lerobot refuses once it has read its info.json)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.datasets.utils import BackwardCompatibilityError

    try:
        return Path(LeRobotDatasetMetadata(repo_id, revision=revision).root)
    except (BackwardCompatibilityError, NotImplementedError):  # lerobot's answers to v2.1 and to v2.0
        if has_local_copy(repo_id):  # recorded or converted into $HF_LEROBOT_HOME/<repo_id>: read it there
            from lerobot.utils import constants

            return constants.HF_LEROBOT_HOME / repo_id
        return hub_download(repo_id, revision, ["meta/*"])
    except Exception as err:  # lerobot and the hub raise many kinds; the user needs one line
        raise failure(err, repo_id, revision) from err


def hub_download(repo_id: str, revision: str | None, patterns: list[str]) -> Path:
    """The files of a hub dataset matching ``patterns`` at ``revision``, into lerobot's cache: what is there is not
    fetched again, and a download cut short resumes."""
    from huggingface_hub import snapshot_download

    try:
        return Path(snapshot_download(repo_id, repo_type="dataset", revision=revision, cache_dir=hub_cache(),
                                      allow_patterns=patterns))  # fmt: skip
    except Exception as err:  # the hub's errors are many; the user needs one line
        raise failure(err, repo_id, revision) from err


def fetch_with_lerobot(repo_id: str, revision: str | None) -> None:
    """A v3.0 hub dataset's data and videos, into lerobot's cache at ``revision``, by lerobot's own code."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    try:
        LeRobotDataset(repo_id, revision=revision, video_backend="pyav")
    except Exception as err:  # the hub's errors are many; the user needs one line
        raise failure(err, repo_id, revision) from err


def download_pattern(template: str, **known: str) -> str:
    """A path template of info.json as a download pattern: the fields given filled in, every other one ``*``."""
    return re.sub(r"\{[^}]*\}", lambda m: known.get(m[0][1:-1].split(":")[0], "*"), template)


def _version_tag(repo_id: str, version: str) -> str:
    """The repo's tag for codebase ``version``, as lerobot picks it (the newest compatible one)."""
    from lerobot.datasets.utils import BackwardCompatibilityError, get_safe_version

    try:
        return get_safe_version(repo_id, version)
    except (BackwardCompatibilityError, NotImplementedError) as err:  # only older tags: lerobot's v2.1, v2.0 answers
        legacy = _newest_v2_tag(repo_id)
        if legacy is None:
            raise failure(err, repo_id, version) from err
        return legacy
    except RuntimeError:  # lerobot's "no version tag at all"; hub failures are other kinds
        raise SourceError(
            f"dataset {repo_id} has no codebase-version tag (such as {SUPPORTED_VERSION}) on the hub, so lerobot "
            "cannot tell which commit holds a v3.0 dataset: give one with --revision (a branch such as main, a tag "
            "or a commit)"
        ) from None
    except Exception as err:  # the hub's errors are many; the user needs one line
        raise failure(err, repo_id, version) from err


def _newest_v2_tag(repo_id: str) -> str | None:
    """The repo's newest ``v2.x`` tag: featcache reads v2.0 and v2.1 itself."""
    from huggingface_hub import HfApi

    tags = [tag.name for tag in HfApi().list_repo_refs(repo_id, repo_type="dataset").tags]
    legacy = [(int(m[1]), int(m[2]), name) for name in tags if (m := VERSION.match(name)) and int(m[1]) == 2]
    return max(legacy)[2] if legacy else None


def failure(err: Exception, where: str | Path, revision: str | None) -> SourceError:
    """One line for a dataset that cannot be opened or fetched: what to do where the hub failed."""
    from featcache.hub import download_command, explain, one_line

    if isinstance(where, str):  # a hub repo id
        label = f"dataset {where}" + (f" at revision {revision}" if revision else "")
        command = download_command(where, "dataset", revision, cache_dir=hub_cache())
        message = explain(err, where, "dataset", label, command)
        if message is not None:
            return SourceError(message)
    return SourceError(f"cannot read LeRobot dataset {where}: {one_line(err)}")
