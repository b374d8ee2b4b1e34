"""The hub answering 404, 401/403 (a gated repo), 500, or dropping a download: each is one line (exit 2) naming the
repo and what to do; nothing partial reaches the cache, and once the hub recovers a rerun gets the original bytes."""

from __future__ import annotations

import socket
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from featcache.errors import TeacherError
from featcache.store import open_store
from featcache.teachers.registry import resolve_teacher
from tests.hub.helpers import CAMERA, DATASET, WEIGHTS, error_line, extract_args, featcache
from tests.hub.server import HubServer, folder_files

DATA = "data/chunk-000/file-000.parquet"
VIDEO = f"videos/{CAMERA}/chunk-000/file-000.mp4"


@pytest.fixture(scope="module")
def reference(release, checkpoint, tmp_path_factory) -> np.ndarray:
    """The features extracted from the release's own folder, with the checkpoint's own file."""
    out = tmp_path_factory.mktemp("reference") / "local.zarr"
    result = featcache(*extract_args(out, "--root", str(release.root), weights=str(checkpoint)))
    assert result.exit_code == 0, result.output
    return open_store(out).features(CAMERA)[:]


def _served(release, checkpoint) -> dict[str, bytes]:
    return release.files | {"model.safetensors": checkpoint.read_bytes()}


def _partial_files(home: Path, served: dict[str, bytes]) -> list[Path]:
    """Files in the caches that are not a whole served file: leftovers of an interrupted download."""
    whole = set(served.values())
    blobs = [p for p in home.rglob("*") if p.is_file() and p.parent.name == "blobs"]
    return sorted([p for p in blobs if p.read_bytes() not in whole] + list(home.rglob("*.incomplete")))


def _whole_downloads(hub: HubServer, served: dict[str, bytes]) -> Counter[str]:
    """How often each file was sent whole, in one answer."""
    return Counter(r.path for r in hub.requests if r.path in served and r.body_bytes == len(served[r.path]))


FAILURES = {
    "dataset API answers 500": (dict(repo=DATASET, route="refs", status=500), DATASET, "the hub failed"),
    "dataset file answers 500": (dict(repo=DATASET, route="cdn", path=DATA, status=500), DATASET, "the hub failed"),
    "dataset download drops": (dict(repo=DATASET, route="cdn", path=VIDEO, cut_at=1000), DATASET, "broke off"),
    "weights answer 500": (dict(repo=WEIGHTS, route="resolve", status=500), WEIGHTS, "the hub failed"),
    "weights download drops": (dict(repo=WEIGHTS, route="cdn", cut_at=100_000), WEIGHTS, "broke off"),
}


@pytest.mark.parametrize(("fault", "repo", "says"), FAILURES.values(), ids=FAILURES)
def test_a_failing_hub_is_one_line_and_leaves_nothing_partial(
    hub, repos, release, checkpoint, reference, tmp_path, fault, repo, says
):
    hub.fail(**fault)
    failed = featcache(*extract_args(tmp_path / "s.zarr"))
    assert failed.exit_code == 2
    line = error_line(failed)
    assert repo in line and says in line and ("try again later" in line or "run again" in line), line
    assert not (tmp_path / "s.zarr").exists()  # nothing was computed
    served = _served(release, checkpoint)
    assert _partial_files(tmp_path / "home", served) == []

    hub.faults.clear()
    result = featcache(*extract_args(tmp_path / "s.zarr"))
    assert result.exit_code == 0, result.output
    # Over both runs every file arrived whole exactly once: what had arrived was kept, nothing partial was reused.
    assert set(_whole_downloads(hub, served).values()) == {1} and set(_whole_downloads(hub, served)) == set(served)
    snapshot = Path(open_store(tmp_path / "s.zarr").provenance.dataset.root)
    assert folder_files(snapshot) == release.files
    np.testing.assert_array_equal(open_store(tmp_path / "s.zarr").features(CAMERA)[:], reference)


def test_a_dropped_download_resumes_where_it_broke_off(hub, repos, release, reference, monkeypatch, tmp_path):
    from huggingface_hub import constants

    # huggingface_hub keeps what it read in whole 10 MB chunks, so only a file far larger than the test's resumes;
    # with 1 kB chunks this one does, as a real dataset's files do.
    monkeypatch.setattr(constants, "DOWNLOAD_CHUNK_SIZE", 1024)
    size, cut = len(release.files[VIDEO]), 2048
    hub.fail(repo=DATASET, route="cdn", path=VIDEO, cut_at=cut, times=1)
    result = featcache(*extract_args(tmp_path / "s.zarr"))
    assert result.exit_code == 0, result.output
    gets = [(r.range, r.status, r.body_bytes) for r in hub.requests if r.route == "cdn" and r.path == VIDEO]
    assert gets == [(None, 200, cut), (f"bytes={cut}-", 206, size - cut)]
    assert folder_files(Path(open_store(tmp_path / "s.zarr").provenance.dataset.root))[VIDEO] == release.files[VIDEO]
    np.testing.assert_array_equal(open_store(tmp_path / "s.zarr").features(CAMERA)[:], reference)


def test_what_is_not_on_the_hub_is_one_line(hub, repos, tmp_path):
    for source, says in [
        (("--repo-id", "lab/nothing"), "dataset lab/nothing at revision v3.0 is not on the hub"),
        (("--repo-id", DATASET, "--revision", "no-such-branch"), "revision no-such-branch does not exist on the hub"),
    ]:
        failed = featcache(*extract_args(tmp_path / "s.zarr", *source))
        assert failed.exit_code == 2 and says in error_line(failed)
    assert "hf auth login" in error_line(featcache(*extract_args(tmp_path / "s.zarr", "--repo-id", "lab/nothing")))

    hub.publish("model", "lab/no-checkpoint", {"README.md": b"# nothing here\n"})
    for weights, says in [
        ("lab/no-weights", "teacher checkpoint lab/no-weights is not on the hub"),
        ("lab/no-checkpoint", "teacher checkpoint lab/no-checkpoint has no file model.safetensors on the hub"),
    ]:
        failed = featcache(*extract_args(tmp_path / "s.zarr", weights=weights))
        assert failed.exit_code == 2 and says in error_line(failed)
    assert 404 in {r.status for r in hub.requests}


@pytest.mark.parametrize(("kind", "repo", "page"), [("dataset", DATASET, "datasets/lab/tabletop"),
                                                    ("model", WEIGHTS, "lab/vggt-tiny")])  # fmt: skip
def test_a_gated_repo_says_to_accept_its_licence(hub, release, checkpoint, monkeypatch, tmp_path, kind, repo, page):
    hub.publish("dataset", DATASET, release.files, tags=("v3.0",), gated=kind == "dataset")
    hub.publish("model", WEIGHTS, {"model.safetensors": checkpoint.read_bytes()}, gated=kind == "model")
    for token, status in [(None, 401), ("hf_reader", 403)]:  # anonymous; logged in, licence not accepted
        if token:
            monkeypatch.setenv("HF_TOKEN", token)
        hub.requests.clear()
        failed = featcache(*extract_args(tmp_path / "s.zarr"))
        assert failed.exit_code == 2
        line = error_line(failed)
        assert f"{repo}" in line and f"accept its licence at {hub.url}/{page}" in line and "HF_TOKEN" in line, line
        assert status in {r.status for r in hub.requests if r.repo == repo}
    hub.grant(kind, repo, "hf_reader")
    hub.requests.clear()
    result = featcache(*extract_args(tmp_path / "s.zarr"))
    assert result.exit_code == 0, result.output
    files = [r for r in hub.requests if r.repo == repo and r.route in ("resolve", "cdn")]
    assert {r.token for r in files if r.route == "resolve"} == {"hf_reader"}
    assert {r.token for r in files if r.route == "cdn"} == {None}  # the token stays with the hub, off the CDN


def test_an_unreachable_hub_is_one_line(hub, monkeypatch, tmp_path):
    from huggingface_hub import constants

    with socket.socket() as closed:  # a port of this machine that nothing listens on
        closed.bind(("127.0.0.1", 0))
        nowhere = f"http://127.0.0.1:{closed.getsockname()[1]}"
        monkeypatch.setenv("HF_ENDPOINT", nowhere)
        monkeypatch.setattr(constants, "ENDPOINT", nowhere)
        template = nowhere + "/{repo_id}/resolve/{revision}/{filename}"
        monkeypatch.setattr(constants, "HUGGINGFACE_CO_URL_TEMPLATE", template)
        failed = featcache(*extract_args(tmp_path / "s.zarr"))
    assert failed.exit_code == 2
    line = error_line(failed)
    assert line.startswith(f"cannot reach the hub at {nowhere} for teacher checkpoint {WEIGHTS}"), line
    assert f"`hf download {WEIGHTS} model.safetensors`" in line


def test_a_python_caller_gets_the_same_line(hub, repos):
    hub.fail(repo=WEIGHTS, route="cdn", cut_at=10)
    with pytest.raises(TeacherError, match=f"download of teacher checkpoint {WEIGHTS} .* broke off") as failure:
        resolve_teacher("vggt-tiny", weights=WEIGHTS)
    assert "\n" not in str(failure.value)


def test_a_failing_hub_is_told_at_once_for_weights_as_for_datasets(hub, repos, tmp_path):
    hub.fail(repo=WEIGHTS, route="resolve", status=500)
    failed = featcache(*extract_args(tmp_path / "s.zarr"))
    assert failed.exit_code == 2 and "the hub failed on teacher checkpoint" in error_line(failed)
    # One request, as a dataset's: not hf_hub_download's retries (half a minute of back-off without this test's).
    assert len([r for r in hub.requests if r.route == "resolve"]) == 1


def test_the_hubs_messages_are_logged_once(hub, repos, tmp_path, caplog):
    import logging

    from huggingface_hub.utils import logging as hub_logging

    from featcache.hub import route_hub_logs

    route_hub_logs()
    library = hub_logging.get_logger()
    with caplog.at_level(logging.WARNING):
        hub_logging.get_logger("huggingface_hub.utils._http").warning("Retrying in 1s [Retry 1/5].")
    assert library.handlers == [] and [r.getMessage() for r in caplog.records] == ["Retrying in 1s [Retry 1/5]."]
