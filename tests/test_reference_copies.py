"""The reference files carried under tests/reference are the shared reference data, byte for byte."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from tests.conftest import REFERENCE_DIR

SHARED = Path(__file__).resolve().parents[2] / "shared" / "reference"


def _carried() -> list[Path]:
    return sorted(p.relative_to(REFERENCE_DIR) for p in REFERENCE_DIR.rglob("*") if p.is_file())


def test_the_carried_files_are_there():
    names = {str(p) for p in _carried()}
    assert {"vggt_tiny_ref_a.weights.safetensors", "lam_tiny_ref_a/lam_tiny_ref_a.ckpt",
            "univla_tiny_ref_a/model.safetensors", "univla_7b_state_dict.tsv"} <= names


@pytest.mark.skipif(not SHARED.is_dir(), reason="no shared/reference beside this clone to compare with")
@pytest.mark.parametrize("name", _carried(), ids=str)
def test_a_carried_file_equals_the_shared_one(name):
    digest = lambda p: hashlib.sha256(p.read_bytes()).hexdigest()
    assert digest(REFERENCE_DIR / name) == digest(SHARED / name)
