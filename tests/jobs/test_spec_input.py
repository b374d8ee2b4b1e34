"""Job spec files that are not what a spec is: one line, exit 2, and nothing created."""

from __future__ import annotations

import pytest
from click.testing import CliRunner

from featcache.cli import main


def run(spec) -> object:
    return CliRunner().invoke(main, ["run", str(spec)])


def test_a_binary_spec_file_is_one_line(tmp_path):
    spec = tmp_path / "job.toml"
    spec.write_bytes(b"[store]\npath = \"s\"\n\xff\xfe\x00binary")
    result = run(spec)
    assert result.exit_code == 2 and f"job spec {spec} is not UTF-8 text (byte 19 is 0xff)" in result.output
    assert result.exception is None or isinstance(result.exception, SystemExit)
    folder = tmp_path / "folder.toml"
    folder.mkdir()
    assert run(folder).exit_code == 2


def test_a_nul_in_a_path_is_one_line(tmp_path):
    spec = tmp_path / "job.toml"
    spec.write_text('[store]\npath = "s\\u0000x"\n[source]\nroot = "d"\n')
    result = run(spec)
    assert result.exit_code == 2 and "store.path holds a NUL character" in result.output
    assert list(tmp_path.iterdir()) == [spec]



def _spec(tmp_path, dataset, **lines: str):
    """A spec of the sample dataset and a tiny teacher, with ``lines`` added to their sections."""
    sections = {"source": f'root = "{dataset}"\n', "teacher": 'name = "vggt-tiny"\nrandom_init = true\ngrid = [4, 4]\n',
                "store": 'path = "s.zarr"\n', "cluster": ""}  # fmt: skip
    spec = tmp_path / "job.toml"
    spec.write_text("".join(f"[{name}]\n{text}{lines.get(name, '')}" for name, text in sections.items()))
    return spec


@pytest.mark.parametrize(("section", "line", "message"), [
    ("store", "frames_per_shard = 9223372036854775807", "--frames-per-shard must be <= 65536, got 9223372036854775807"),
    ("cluster", f"batch_size = {10**12}", f"--batch-size must be <= 4096, got {10**12}"),
    ("cluster", f"workers = {2**40}", f"--workers must be <= 1024, got {2**40}"),
    ("cluster", f"max_in_flight = {2**63 - 1}", f"cluster.max_in_flight must be <= 65536, got {2**63 - 1}"),
    ("teacher", f"seed = {2**64}", f"--seed must be <= {2**63 - 1}, got {2**64}"),
])  # fmt: skip
def test_integers_past_their_range_are_one_line_before_any_store(sample_dataset, tmp_path, section, line, message):
    spec = _spec(tmp_path, sample_dataset, **{section: line + "\n"})
    result = run(spec)
    assert result.exit_code == 2 and f"{spec}: {message}" in result.output, result.output
    assert '"status": "bad-input"' in result.output and "Traceback" not in result.output
    assert list(tmp_path.iterdir()) == [spec]


def test_a_spec_runs_device_hint_names_its_cluster_device(sample_dataset, tmp_path, monkeypatch):
    import torch

    monkeypatch.setattr(torch.cuda, "device_count", lambda: 0)
    result = run(spec := _spec(tmp_path, sample_dataset, cluster='device = "cuda"\n'))
    assert result.exit_code == 2, result.output
    assert '[cluster] device = "cuda": no CUDA device is visible here; use [cluster] device = "cpu"' in result.output
    assert list(tmp_path.iterdir()) == [spec]
