"""`featcache inspect`: a picture of any array of patch features, and statistics that compare runs and teachers."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from featcache.cli import main
from featcache.statistics import array_statistics
from featcache.store import open_store


def invoke(*args: str):
    return CliRunner().invoke(main, list(args), catch_exceptions=False)


@pytest.fixture(scope="module")
def pi3_store(sample_dataset, tmp_path_factory):
    """A store holding Pi3's features and latent actions, and no VGGT features."""
    out = tmp_path_factory.mktemp("inspect") / "store.zarr"
    for teacher in (["--teacher", "pi3-tiny", "--grid", "4x4"], ["--teacher", "univla-lam-tiny", "--lam-window", "2"]):
        result = invoke("extract", "--root", str(sample_dataset), *teacher, "--random-init", "--out", str(out))
        assert result.exit_code == 0, result.output
    return out


def test_the_png_draws_pi3_features_where_the_store_has_no_vggt_ones(pi3_store, tmp_path):
    png = tmp_path / "preview.png"
    result = invoke("inspect", str(pi3_store), "--png", str(png), "--json")
    assert result.exit_code == 0, result.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and json.loads(result.output)["png"] == str(png)
    codes_only = invoke("inspect", str(pi3_store), "--array", "latent_actions", "--png", str(png))
    assert codes_only.exit_code == 2 and "--array latent_actions has no picture" in codes_only.output


def test_statistics_are_those_of_the_stored_rows(pi3_store):
    """The JSON's numbers are the rows' own: recomputed here from the rows the store serves."""
    printed = json.loads(invoke("inspect", str(pi3_store), "--json", "--stats-frames", "100").output)["arrays"]
    store = open_store(pi3_store, array="pi3_features")
    camera = store.cameras[0]
    described = printed["pi3_features"]["statistics"][camera]
    rows = store.targets(camera, np.arange(store.layout.num_frames)).astype(np.float64)
    assert described["frames"] == store.layout.num_frames  # every frame, as fewer than 100 are written
    tokens = rows.reshape(-1, rows.shape[-1])
    assert described["token_norm"]["mean"] == pytest.approx(np.linalg.norm(tokens, axis=1).mean())
    assert described["channel_std"]["mean"] == pytest.approx(tokens.std(axis=0).mean())
    assert sum(described["pca_variance"]) <= 1 and described["pca_variance"] == sorted(described["pca_variance"])[::-1]
    codes = printed["latent_actions"]["statistics"][camera]
    served = open_store(pi3_store, array="latent_actions").targets(camera, np.arange(store.layout.num_frames))
    assert codes["codes_used"] == len(np.unique(served))


def test_statistics_of_a_camera_with_nothing_written_say_so(pi3_store, monkeypatch):
    store = open_store(pi3_store, array="pi3_features")
    monkeypatch.setattr(type(store), "done_shards", lambda self, camera, refresh=False: frozenset())
    assert array_statistics(store, store.cameras[0]) == {"frames": 0}
    text = invoke("inspect", str(pi3_store), "--stats-frames", "0").output
    assert "statistics" not in text
