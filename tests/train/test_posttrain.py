"""glad-train posttrain: the samples UniVLA's post-training makes, from the store alone; refusals; the export that
UniVLA's evaluation loads (and load_univla, and peft) equal to the trained model; resume equal to a straight run."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from safetensors.torch import load_file

from featcache.runner import ExtractOptions, extract
from featcache.sources import SourceSpec, open_source
from featcache.store import open_store
from featcache.teachers.registry import resolve_teacher
from glad_train import PosttrainConfig
from glad_train.cli import main
from glad_train.data import ActionStatistics, chunk_frames, load_tokenizer, read_actions, univla_gripper
from glad_train.errors import ConfigError
from glad_train.model import build_univla, load_action_decoder, load_univla, pixel_values, save_univla, tiny_config
from glad_train.train import POSTTRAIN, Trainer, posttrain
from tests.train.conftest import TOP

LENGTHS = [16, 14, 18]
WINDOW = 12


def lam(config_file: Path, window: int):
    return resolve_teacher("univla-lam", config=config_file, random_init=True, seed=2, lam_window=window)


def _extract(dataset: Path, teacher, out: Path) -> None:
    extract(SourceSpec(root=str(dataset), cameras=(TOP,)), teacher,
            ExtractOptions(out=str(out), frames_per_shard=8, progress=False))  # fmt: skip


@pytest.fixture(scope="module")
def libero_like(tmp_path_factory, lam_config_file) -> tuple[Path, Path]:
    """A dataset of episodes longer than a chunk, and its store: 16x16 features and latent actions of window 12."""
    from featcache.sample import write_sample_dataset

    root = tmp_path_factory.mktemp("posttrain")
    dataset = write_sample_dataset(root / "dataset", lengths=LENGTHS, cameras={TOP: "video"}, image_size=(48, 64))
    store = root / "store.zarr"
    _extract(dataset, resolve_teacher("vggt-tiny", random_init=True, seed=1, grid=(16, 16)), store)
    _extract(dataset, lam(lam_config_file, WINDOW), store)
    return dataset, store


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory) -> Path:
    """A tiny student to start from, as a pretraining run exports it."""
    tokenizer = load_tokenizer(None)
    torch.manual_seed(3)
    folder = tmp_path_factory.mktemp("pretrained") / "student"
    save_univla(build_univla(tiny_config(tokenizer.size, tokenizer.pad_id)), folder)
    (folder / "preprocessor_config.json").write_text("{}")  # as UniVLA's release holds its processor
    return folder


def config(store: Path, out: Path, **overrides) -> PosttrainConfig:
    defaults = dict(cache=str(store), out=str(out), steps=4, batch_size=2, progress=False, plot=False, lora_rank=4,
                    decoder_width=64)  # fmt: skip
    return PosttrainConfig(**(defaults | overrides))


def test_items_are_univlas_samples_never_across_an_episode(libero_like, tmp_path):
    dataset, store = libero_like
    recipe = Trainer(config(store, tmp_path / "run"), POSTTRAIN)
    recipe.setup()
    try:
        info = open_source(SourceSpec(root=str(dataset))).info
        frames = recipe.data.train_data.frames
        assert frames.tolist() == chunk_frames(info, [0, 1, 2], WINDOW).tolist()
        assert frames.tolist() == [*range(0, 5), *range(16, 19), *range(30, 37)]  # t + 11 in t's episode
        codes = open_store(store, array="latent_actions")
        raw = univla_gripper(read_actions(dataset, "action", info.num_frames))
        statistics = ActionStatistics.of(raw, len(info.episodes))
        act = recipe.data.tokenizer.act_ids
        with_history = 0
        for position, frame in enumerate(frames):
            item = recipe.data.train_data[position]
            assert item["index"] == frame
            target = [act[c] for c in codes.targets(TOP, [frame])[0]]
            eos = recipe.data.tokenizer.eos_id
            assert item["labels"][-5:].tolist() == [*target, eos] == item["input_ids"][-5:].tolist()
            assert (item["labels"][:-5] == -100).all()
            prompt = item["input_ids"][:-5].tolist()
            history = [act[c] for c in codes.targets(TOP, [frame - 1])[0]] if frame - 1 >= 0 else []
            if any(i in act for i in prompt):
                with_history += 1
                assert frame not in (0, 16, 30)  # an episode's first frame has no previous step
                assert [i for i in prompt if i in act] == history
            expected = statistics.normalise(raw[frame : frame + WINDOW])
            assert np.allclose(item["actions"].numpy(), expected, atol=1e-6)
            assert item["actions"].shape == (WINDOW, 7) and float(item["actions"][:, :6].abs().max()) <= 1.0
        assert 0 < with_history < len(frames)  # drawn with probability 1/2
        assert recipe.data.sampler.with_epoch  # ... and anew each epoch, as UniVLA draws it per sample
        drawn = [[len(recipe.data.train_data[(epoch, i)]["input_ids"]) for i in range(len(frames))] for epoch in (0, 1)]
        assert drawn[0] != drawn[1]
    finally:
        recipe.cleanup()


def test_the_export_is_what_univla_and_load_univla_load(libero_like, pretrained, tmp_path):
    _, store = libero_like
    recipe = Trainer(config(store, tmp_path / "run", init_from=str(pretrained), save_every=2, steps=3), POSTTRAIN)
    recipe.run()
    exported = tmp_path / "run" / "checkpoints" / "step_00000003"
    assert {"config.json", "model.safetensors", "action_decoder.pt", "alignment_head.pt", "dataset_statistics.json",
            "adapter", "preprocessor_config.json"} <= {p.name for p in exported.iterdir()}  # fmt: skip
    assert (tmp_path / "run" / "checkpoints" / "step_00000002" / "adapter" / "adapter_config.json").is_file()
    statistics = json.loads((exported / "dataset_statistics.json").read_text())
    assert list(statistics) == ["dataset"] and statistics["dataset"]["action"]["mask"] == [True] * 6 + [False]
    model = recipe.model.eval()
    batch = next(iter(recipe.data.loader))
    inputs = dict(input_ids=batch["input_ids"], attention_mask=batch["attention_mask"],
                  pixel_values=pixel_values(batch["pixels"]))  # fmt: skip
    with torch.no_grad():
        trained = model.student(**inputs).logits
        merged = load_univla(exported).eval()(**inputs).logits
        adapted = load_univla(pretrained, adapter=exported / "adapter").eval()(**inputs).logits
    assert torch.allclose(merged, trained, atol=1e-4) and torch.allclose(adapted, trained, atol=1e-5)
    decoder = load_action_decoder(exported / "action_decoder.pt")
    assert all(torch.equal(decoder.state_dict()[k], v) for k, v in model.decoder.state_dict().items())
    assert all(torch.equal(v, model.align.state_dict()[k])
               for k, v in torch.load(exported / "alignment_head.pt").items())  # fmt: skip


def test_resume_continues_exactly_as_an_uninterrupted_run(libero_like, tmp_path):
    _, store = libero_like
    common = dict(steps=4, grad_accum=2)
    whole = posttrain(config(store, tmp_path / "whole", **common))
    first = posttrain(config(store, tmp_path / "parts", stop_after=2, **common))
    second = posttrain(config(store, tmp_path / "parts", resume="latest", **common))
    terms = ("loss", "action_ce", "action_l1", "distill", "lr")
    assert [[r[k] for k in terms] for r in first.history + second.history] == [[r[k] for k in terms]
                                                                                  for r in whole.history]
    final = [load_file(f"{run.checkpoint}/model.safetensors") for run in (whole, second)]
    assert final[0].keys() == final[1].keys() and all(torch.equal(final[0][k], final[1][k]) for k in final[0])
    # UniVLA's StepLR(int(0.8 * steps), 0.1): steps 0..2 at 3.5e-4, step 3 on at a tenth (each record names the
    # learning rate of the step after it).
    assert [r["lr"] for r in whole.history] == pytest.approx([3.5e-4, 3.5e-4, 3.5e-5, 3.5e-5])


def test_a_gripper_already_open_is_one_is_left_as_it_is(libero_like, tmp_path):
    dataset, store = libero_like
    recipe = Trainer(config(store, tmp_path / "run", gripper="open-is-one"), POSTTRAIN)
    recipe.setup()
    try:
        raw = read_actions(dataset, "action", recipe.data.paired.info.num_frames)
        frame = int(recipe.data.train_data.frames[0])
        assert np.allclose(recipe.data.train_data[0]["actions"][:, 6].numpy(), raw[frame : frame + WINDOW, 6])
    finally:
        recipe.cleanup()


@pytest.mark.parametrize("option, message", [({"align_layer": 3}, "--align-layer"),
                                             ({"freeze_vision": True}, "--freeze-vision")])  # fmt: skip
def test_pretraining_options_post_training_cannot_honour_are_refused(option, message):
    with pytest.raises(ConfigError, match=message):
        PosttrainConfig(cache="store.zarr", **option)


def test_without_alignment_the_distillation_term_trains_nothing(libero_like, tmp_path, monkeypatch, caplog):
    from glad_train.data import TargetReader

    def never(self, batch):
        raise AssertionError("--no-align read the store's targets")

    monkeypatch.setattr(TargetReader, "__call__", never)
    _, store = libero_like
    with caplog.at_level("INFO", logger="glad_train"):
        result = posttrain(config(store, tmp_path, steps=1, no_align=True))
    record = result.history[-1]
    assert record["loss"] == pytest.approx(record["action_ce"] + record["action_l1"])
    assert "distill" not in record
    assert result.trains_on["alignment"] is False
    assert "alignment off (--no-align): targets not read" in caplog.text
    exported = Path(result.checkpoint)
    assert (exported / "action_decoder.pt").is_file() and not (exported / "alignment_head.pt").exists()


def test_post_training_says_what_it_trains_on(libero_like, tmp_path, caplog):
    _, store = libero_like
    with caplog.at_level("INFO", logger="glad_train"):
        result = posttrain(config(store, tmp_path, steps=1))
    trains_on = result.trains_on
    assert trains_on["alignment"] is True
    assert trains_on["actions"] | {"teacher": None} == {"kind": "latent codes", "array": "latent_actions",
                                                       "teacher": None, "window": WINDOW, "chunks": "action"}
    assert result.to_dict()["trains_on"] == trains_on
    assert "alignment on" in caplog.text and f"window {WINDOW}), chunks of column 'action'" in caplog.text


@pytest.mark.parametrize("case", ["no codes", "another window", "too few frames"])
def test_stores_that_cannot_post_train_are_refused(libero_like, lam_config_file, tmp_path, case):
    dataset, store = libero_like
    other = tmp_path / "store.zarr"
    shutil.copytree(store, other)
    shutil.rmtree(other / TOP / "latent_actions")
    attribute = json.loads((other / "zarr.json").read_text())
    del attribute["attributes"]["featcache"]["arrays"]["latent_actions"]
    (other / "zarr.json").write_text(json.dumps(attribute))
    expected = {"no codes": (ConfigError, "--lam-window 12 --out"),
                "another window": (ConfigError, "latent actions of window 3; post-training with --window 12"),
                "too few frames": (ConfigError, "has the 20 frames of one action chunk")}[case]  # fmt: skip
    window = {"another window": 3, "too few frames": 20}.get(case)
    if window is not None:
        _extract(dataset, lam(lam_config_file, window), other)
    with pytest.raises(expected[0], match=expected[1]):
        posttrain(config(other, tmp_path / "run", window=20 if case == "too few frames" else WINDOW))


@pytest.mark.parametrize("column, message", [("nothing_here", "has no column 'nothing_here'"),
                                             ("observation.state", "dimensions; UniVLA's action decoder predicts")])
def test_action_columns_that_cannot_be_decoded_to_are_one_line_exit_2(libero_like, tmp_path, column, message):
    _, store = libero_like
    result = CliRunner().invoke(main, ["posttrain", "--cache", str(store), "--out", str(tmp_path), "--steps", "1",
                                       "--action-column", column, "--no-progress", "--no-plot"])
    assert result.exit_code == 2 and message in result.output and "Traceback" not in result.output


def test_fsdp_on_two_processes_trains_as_one_process(libero_like, tmp_path):
    import torch.multiprocessing as mp

    from tests.train.distributed_worker import run_posttrain_rank
    from tests.train.test_distributed import _free_port

    _, store = libero_like
    common = dict(steps=3, grad_accum=2, device="cpu", progress=False, plot=False, lora_rank=4, decoder_width=64)
    mp.spawn(run_posttrain_rank, args=(2, _free_port(), str(store), str(tmp_path), common), nprocs=2, join=True)
    sharded = torch.load(tmp_path / "posttrain-fsdp.pt", weights_only=False)
    single = posttrain(PosttrainConfig(cache=str(store), out=str(tmp_path / "single"), batch_size=2, **common))
    terms = ("loss", "action_ce", "action_l1", "distill")
    assert [r[k] for r in sharded["history"] for k in terms] == pytest.approx(
        [r[k] for r in single.history for k in terms], abs=1e-4)
    merged = [load_file(f"{folder}/model.safetensors") for folder in (sharded["checkpoint"], single.checkpoint)]
    assert all(torch.allclose(merged[0][k], merged[1][k], atol=1e-4) for k in merged[1])


def test_post_training_reads_an_rlds_folder(lam_config_file, tmp_path):
    from tests.helpers import write_rlds_dataset

    rlds = write_rlds_dataset(tmp_path / "rlds" / "1.0.0", [[16, 14], [18]], cameras=("image",))
    store = tmp_path / "store.zarr"
    for teacher in (resolve_teacher("vggt-tiny", random_init=True, seed=1, grid=(16, 16)), lam(lam_config_file, WINDOW)):
        extract(SourceSpec(root=str(rlds)), teacher, ExtractOptions(out=str(store), frames_per_shard=8, progress=False))
    result = posttrain(config(store, tmp_path / "run", steps=1))
    assert result.steps == 1 and result.final["action_l1"] > 0
    statistics = json.loads((Path(result.checkpoint) / "dataset_statistics.json").read_text())
    # Keyed by TFDS's name of the dataset, as UniVLA keys libero_spatial_no_noops.
    assert list(statistics) == ["sample_rlds"] and statistics["sample_rlds"]["num_transitions"] == 48
