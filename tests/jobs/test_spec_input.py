"""Job spec files that are not what a spec is: one line, exit 2, and nothing created."""

from __future__ import annotations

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
