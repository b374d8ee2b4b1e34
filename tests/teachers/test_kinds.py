"""Every teacher is resolved by asking its kind's record: the provenance each kind records is the one stores were
written with (so those stores open, resume and verify), and the refusals of names and options come from the record."""

from __future__ import annotations

import pytest

from featcache.arrays import ARRAY_KINDS
from featcache.crop import PREPROCESSINGS
from featcache.errors import TeacherError
from featcache.teachers.kinds import TEACHER_KINDS, register_teacher, teacher_kind
from featcache.teachers.registry import resolve_teacher, spec_from_provenance

# What featcache wrote into a store's provenance for each kind before the kinds were records (commit 0b80008), less
# the config (the config class's own to_dict).
RANDOM = {"random_init_seed": 5, "real_teacher": False, "weights": None, "weights_sha256": None}
WRITTEN = {
    ("vggt-tiny", (("grid", (4, 4)), ("window", 2), ("layer", -2), ("precision", "bf16"))): RANDOM | {
        "name": "vggt-tiny", "grid": [4, 4], "layer": -2, "window": 2, "precision": "bf16",
        "preprocessing": "vggt-crop-518: width to 518, height to round(H*518/W/14)*14 (Pillow bicubic), centre crop to "
                         "518",
    },
    ("pi3-tiny", (("grid", (4, 4)),)): RANDOM | {
        "name": "pi3-tiny", "grid": [4, 4], "layer": -1, "window": 1, "precision": None,
        "preprocessing": "pi3-lanczos-255000px/to-tensor",
    },
    ("univla-lam-tiny", (("lam_window", 3),)): RANDOM | {
        "name": "univla-lam-tiny", "window": 3, "precision": "fp32",
        "preprocessing": "resize-lanczos3-224-naive/to-tensor",
    },
}  # fmt: skip


@pytest.mark.parametrize(("teacher", "written"), WRITTEN.items(), ids=[name for name, _ in WRITTEN])
def test_each_kind_records_the_provenance_stores_were_written_with(teacher, written):
    name, fields = teacher
    spec = resolve_teacher(name, random_init=True, seed=5, **dict(fields))
    kind = teacher_kind(name)
    provenance = spec.provenance()
    assert provenance.pop("config") == kind.presets[name].to_dict() and provenance == written
    assert isinstance(spec, kind.spec) and spec_from_provenance(spec.provenance()) == spec


def test_every_kind_fills_a_registered_array_and_a_pooled_one_shows_a_known_region():
    assert list(TEACHER_KINDS) == ["VGGT", "Pi3", "LAM"]
    for kind in TEACHER_KINDS.values():
        assert kind.array in ARRAY_KINDS and all(teacher_kind(name) is kind for name in [*kind.presets, kind.custom])
    assert TEACHER_KINDS["VGGT"].region is PREPROCESSINGS[TEACHER_KINDS["VGGT"].spec.preprocessing]
    assert TEACHER_KINDS["Pi3"].region.seen_rows(480, 640) == (0, 480) and TEACHER_KINDS["LAM"].region is None


@pytest.mark.parametrize(
    ("teacher", "fields", "message"),
    [
        ("vggt-9b", {}, "unknown teacher 'vggt-9b'; known: vggt-1b, vggt-tiny, pi3, pi3-tiny, univla-lam, univla-lam-"),
        ("pi3-custom", {}, "--teacher pi3-custom needs --teacher-config JSON (Pi3 config fields)"),
        ("lam-custom", {}, "--teacher lam-custom needs --teacher-config JSON (LAM config fields)"),
        ("univla-lam-tiny", {"layer": 0, "precision": "bf16"}, "--layer, --precision apply to VGGT teachers"),
        ("pi3-tiny", {"lam_window": 3}, "--lam-window applies to the latent action model (--teacher univla-lam), not "
         "pi3-tiny"),
    ],
)
def test_names_and_options_a_kind_does_not_take_are_refused_by_its_record(teacher, fields, message):
    with pytest.raises(TeacherError, match="^" + message.replace("(", r"\(").replace(")", r"\)")):
        resolve_teacher(teacher, random_init=True, **fields)


def test_the_value_a_kind_runs_with_may_be_asked_for_and_a_name_belongs_to_one_kind():
    assert resolve_teacher("univla-lam-tiny", random_init=True, precision="fp32").precision == "fp32"
    with pytest.raises(ValueError, match="already registered"):
        register_teacher(TEACHER_KINDS["Pi3"])
