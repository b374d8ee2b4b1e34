"""The package structure holds: every name one module of featcache or glad_train imports from another is in that
module's ``__all__`` (its declared interface), so what a module offers is written where it is defined."""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("featcache", "glad_train")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for package in PACKAGES for p in (ROOT / package).rglob("*.py") if p.stem != "__main__"}


def _exports(module: str) -> set[str] | None:
    return getattr(importlib.import_module(module), "__all__", None)


def _imported(path: Path, name: str) -> list[tuple[str, str, int]]:
    """(module, name, line) of every ``from module import name`` of a project module in the file at ``path``."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if not isinstance(node, ast.ImportFrom):
            continue
        if node.level:
            base = package.split(".")[: len(package.split(".")) - node.level + 1]
            module = ".".join(base + ([node.module] if node.module else []))
        else:
            module = node.module
        if module.split(".")[0] in PACKAGES:
            found += [(module, alias.name, node.lineno) for alias in node.names]
    return found


def test_every_name_imported_across_modules_is_exported():
    modules = _modules()
    unexported = []
    for name, path in modules.items():
        for module, imported, line in _imported(path, name):
            if module not in modules or f"{module}.{imported}" in modules:
                continue  # a submodule imported by name
            exports = _exports(module)
            if exports is None or imported not in exports:
                unexported.append(f"{path.relative_to(ROOT)}:{line} imports {imported} from {module}")
    assert not unexported, "names imported but not in their module's __all__:\n" + "\n".join(unexported)


# Names outside code imports (issue 31 kept each where it was): a move must leave them importable from here.
OUTSIDE_NAMES = {
    "featcache.store": ["open_store"],
    "featcache.sources": ["SourceSpec", "open_source"],
    "featcache.teachers.vggt": ["VGGTConfig", "load_aggregator"],
    "featcache.teachers.lam": ["LAMConfig", "load_lam"],
    "featcache.teachers.pi3": ["Pi3Config", "load_pi3", "preprocess"],
    "glad_train.model.univla": ["build_univla", "load_univla", "apply_lora", "pixel_values", "resize_frame"],
    "glad_train.model.action_decoder": ["ActionDecoder", "load_action_decoder"],
    "glad_train.model.posttrain": ["action_losses"],
    "glad_train.data.tokens": ["ACT_TOKENS", "load_tokenizer"],
    "glad_train.data.chunks": ["GRIPPER", "ActionStatistics", "read_actions", "univla_gripper"],
    "glad_train.data": ["crop_targets"],
    "glad_train.eval": ["policy_image", "ActionEnsemble"],
}


def _importable(module: str, name: str) -> bool:
    """Whether ``from module import name`` works: a name of the module, or a submodule of that name."""
    if hasattr(importlib.import_module(module), name):
        return True
    try:
        importlib.import_module(f"{module}.{name}")
    except ModuleNotFoundError:
        return False
    return True


def test_the_names_outside_code_imports_are_where_they_were():
    missing = [f"{module}.{name}" for module, names in OUTSIDE_NAMES.items()
               for name in names if not _importable(module, name)]  # fmt: skip
    assert not missing
