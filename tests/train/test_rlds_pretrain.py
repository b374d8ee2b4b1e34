"""Pretraining on a store extracted from an RLDS folder that holds no latent actions: the action bins come from the
source's own action statistics."""

from __future__ import annotations

import json

from click.testing import CliRunner

from glad_train.cli import main


def test_pretrain_on_an_rlds_store_without_latent_actions_bins_the_folder_actions(tmp_path):
    from featcache.runner import ExtractOptions, extract
    from featcache.sources import SourceSpec
    from featcache.teachers.registry import resolve_teacher
    from tests.helpers import write_rlds_dataset

    rlds = write_rlds_dataset(tmp_path / "rlds" / "1.0.0", [[6, 5], [7]], cameras=("image",))
    store = tmp_path / "store.zarr"
    teacher = resolve_teacher("vggt-tiny", random_init=True, seed=1, grid=(16, 16))
    extract(SourceSpec(root=str(rlds)), teacher, ExtractOptions(out=str(store), frames_per_shard=8, progress=False))
    result = CliRunner().invoke(main, ["pretrain", "--cache", str(store), "--out", str(tmp_path / "run"),
                                       "--steps", "1", "--batch-size", "2", "--no-progress", "--no-plot"])
    assert result.exit_code == 0, result.output
    assert "Traceback" not in result.output
    assert json.loads(result.stdout[result.stdout.index("{"):])["steps"] == 1
