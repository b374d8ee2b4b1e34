"""Every Python snippet of the README and docs/ runs as written, against a small store in its paths' place; one
that needs what a test cannot have (real weights, a GPU, a SLURM cluster) is marked `<!-- snippet: imports -->` and
has its imports resolved, so a renamed or moved name fails here, not in a user's hands."""

from __future__ import annotations

import ast
import importlib
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCUMENTS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
SNIPPET = re.compile(r"(?P<mark><!-- snippet: imports -->\n)?```python\n(?P<code>.*?)```", re.S)
# The paths the snippets name, and the test store that stands in for each.
STORE_PATHS = ("/data/stores/libero.zarr", "libero.zarr", "store.zarr")
CAMERA = "observation.images.image"


def _snippets() -> list:
    found = []
    for document in DOCUMENTS:
        text = document.read_text()
        for match in SNIPPET.finditer(text):
            line = text[: match.start("code")].count("\n") + 1
            found.append(pytest.param(match["code"], bool(match["mark"]), id=f"{document.name}:{line}"))
    return found


@pytest.fixture(scope="module")
def docs_store(tmp_path_factory) -> Path:
    """A store as the snippets assume one: VGGT-like features and latent actions of one camera named as LIBERO's."""
    from click.testing import CliRunner

    from featcache.cli import main
    from featcache.sample import write_sample_dataset

    folder = tmp_path_factory.mktemp("docs")
    dataset = write_sample_dataset(folder / "dataset", lengths=[30, 20], cameras={CAMERA: "video"}, image_size=(64, 64))
    store = folder / "store.zarr"
    for teacher in (["--teacher", "vggt-tiny", "--grid", "16x16"], ["--teacher", "univla-lam-tiny", "--lam-window", "2"]):
        result = CliRunner().invoke(main, ["extract", "--root", str(dataset), *teacher, "--random-init", "--out", str(store)])
        assert result.exit_code == 0, result.output
    return store


def _resolve_imports(code: str) -> None:
    for node in ast.walk(ast.parse(code)):
        if isinstance(node, ast.ImportFrom) and node.module.split(".")[0] in ("featcache", "glad_train"):
            module = importlib.import_module(node.module)
            missing = [alias.name for alias in node.names if not hasattr(module, alias.name)]
            assert not missing, f"{node.module} has no {missing}"
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] in ("featcache", "glad_train"):
                    importlib.import_module(alias.name)


def test_the_docs_have_snippets():
    assert len(_snippets()) >= 5


@pytest.mark.parametrize(("code", "imports_only"), _snippets())
def test_a_documented_snippet_runs(code, imports_only, docs_store, tmp_path, monkeypatch):
    if imports_only:
        compile(code, "<snippet>", "exec")
        _resolve_imports(code)
        return
    for path in STORE_PATHS:
        code = re.sub(rf"([\"']){re.escape(path)}\1", repr(str(docs_store)), code)
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "<snippet>", "exec"), {})
