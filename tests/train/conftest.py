"""Fixtures of the training tests: stores over the session's sample dataset (4 episodes: 5, 3, 7, 4 frames), the
same dataset with a latent-action column, and a small LLaMA-style tokenizer built offline."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

TOP, WRIST = "observation.images.top", "observation.images.wrist"
CAMERA_OFFSET = {TOP: 0.0, WRIST: 1000.0}
CODES_COLUMN = "latent_action"
PROMPT_WORDS = ("▁In", "▁What", "▁action", "▁should", "▁the", "▁robot", "▁take", "▁to", "Out", "▁up")


@pytest.fixture(scope="session")
def train_store(sample_dataset, tmp_path_factory) -> Path:
    """A real extraction: the random-weight tiny teacher, pooled 16x16 (Np = 256, the UniVLA student's grid)."""
    from featcache.runner import ExtractOptions, extract
    from featcache.sources import SourceSpec
    from featcache.teachers.registry import resolve_teacher

    teacher = resolve_teacher("vggt-tiny", random_init=True, seed=1, grid=(16, 16))
    path = tmp_path_factory.mktemp("stores") / "train.zarr"
    extract(SourceSpec(root=str(sample_dataset)), teacher, ExtractOptions(out=str(path), frames_per_shard=4,
                                                                          progress=False))
    return path


def frame_codes(index: np.ndarray) -> np.ndarray:
    """The latent-action codes written for global frames ``index``: four per frame, in 0..15."""
    return (np.asarray(index)[:, None] * 5 + np.arange(4)[None] * 3) % 16


@pytest.fixture(scope="session")
def codes_dataset(sample_dataset, tmp_path_factory) -> Path:
    """The sample dataset with a column of four latent-action codes per frame (``frame_codes``).

    Only the data files and ``info.json`` change, not what the store's fingerprint covers (episodes, cameras), so
    ``train_store`` pairs with it through ``--root``.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = tmp_path_factory.mktemp("datasets") / "codes"
    shutil.copytree(sample_dataset, root)
    for path in sorted((root / "data").rglob("*.parquet")):
        table = pq.read_table(path)
        codes = frame_codes(table.column("index").to_numpy())
        table = table.append_column(CODES_COLUMN, pa.FixedSizeListArray.from_arrays(pa.array(codes.ravel()), 4))
        hf = json.loads(table.schema.metadata[b"huggingface"])  # the datasets features lerobot loads with
        hf["info"]["features"][CODES_COLUMN] = {"feature": {"dtype": "int64", "_type": "Value"}, "length": 4,
                                                 "_type": "List"}
        pq.write_table(table.replace_schema_metadata({b"huggingface": json.dumps(hf).encode()}), path)
    info = json.loads((root / "meta" / "info.json").read_text())
    info["features"][CODES_COLUMN] = {"dtype": "int64", "shape": [4], "names": None}
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    return root


def small_llama_tokenizer(size: int | None = None):
    """A LLaMA-2-style tokenizer built offline: LLaMA's ids 0..258 (specials, byte fallback), printable ASCII, a
    few merged prompt words, then filler tokens up to ``size`` ids (32000: LLaMA-2's count)."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast

    vocab = {"<unk>": 0, "<s>": 1, "</s>": 2} | {f"<0x{byte:02X}>": 3 + byte for byte in range(256)}
    for char in "▁" + "".join(chr(c) for c in range(33, 127)):
        vocab.setdefault(char, len(vocab))
    merges = []
    for word in PROMPT_WORDS:  # merged left to right, as BPE learns them
        for end in range(2, len(word) + 1):
            merges.append((word[: end - 1], word[end - 1]))
            vocab.setdefault(word[:end], len(vocab))
    for filler in range(len(vocab), size or 0):
        vocab[f"<filler_{filler}>"] = filler
    backend = Tokenizer(models.BPE(vocab=vocab, merges=merges, unk_token="<unk>", byte_fallback=True))
    backend.pre_tokenizer = pre_tokenizers.Metaspace(replacement="▁", prepend_scheme="first", split=False)
    backend.post_processor = processors.TemplateProcessing(single="<s> $A", special_tokens=[("<s>", 1)])  # BOS first
    backend.decoder = decoders.Sequence([decoders.Replace("▁", " "), decoders.ByteFallback(), decoders.Fuse()])
    return PreTrainedTokenizerFast(tokenizer_object=backend, bos_token="<s>", eos_token="</s>", unk_token="<unk>")


@pytest.fixture(scope="session")
def tokenizer_dir(tmp_path_factory) -> Path:
    """``small_llama_tokenizer()`` saved as a tokenizer folder, as ``--tokenizer`` takes it."""
    path = tmp_path_factory.mktemp("tokenizer")
    small_llama_tokenizer().save_pretrained(path)
    return path


def write_index_store(path: Path, dataset: Path, teacher, publish: bool = True, skip_shard: int | None = None,
                      feature_dim: int = 8) -> Path:
    """A store whose row i holds the value i (+1000 for the wrist camera) everywhere: targets name their frame."""
    from featcache.runner.run import wanted_provenance
    from featcache.sources import SourceSpec, open_source
    from featcache.store import StoreLayout, create_store

    info = open_source(SourceSpec(root=str(dataset))).info
    layout = StoreLayout(cameras=(TOP, WRIST), num_frames=info.num_frames, row_shape=(teacher.num_patches, feature_dim),
                         frames_per_shard=4, array=teacher.array)  # fmt: skip
    provenance = wanted_provenance(info, teacher, layout)
    episode_index, frame_index = info.frame_indices()
    writer = create_store(path, provenance, episode_index, frame_index)
    for camera in layout.cameras:
        for shard in range(layout.num_shards):
            if shard == skip_shard:
                continue
            start, stop = layout.shard_range(shard)
            rows = np.arange(start, stop, dtype=np.float32)[:, None, None] + CAMERA_OFFSET[camera]
            writer.write_shard(camera, shard, np.broadcast_to(rows, (stop - start, layout.num_patches, feature_dim)))
    if publish:
        writer.publish()
    return path


@pytest.fixture(scope="session")
def index_store(sample_dataset, tiny_teacher, tmp_path_factory) -> Path:
    return write_index_store(tmp_path_factory.mktemp("stores") / "index.zarr", sample_dataset, tiny_teacher)


@pytest.fixture(scope="session")
def other_dataset(tmp_path_factory) -> Path:
    """Same cameras and frame size as the sample dataset, other episodes."""
    from featcache.sample import write_sample_dataset

    return write_sample_dataset(tmp_path_factory.mktemp("datasets") / "other", lengths=[5, 3, 7, 5],
                                cameras={TOP: "video", WRIST: "image"}, image_size=(64, 80))


def tiny_config(store: Path, out: Path, **overrides):
    from glad_train import PretrainConfig

    defaults = dict(cache=str(store), out=str(out), steps=4, batch_size=4, progress=False, plot=False)
    return PretrainConfig(**(defaults | overrides))
