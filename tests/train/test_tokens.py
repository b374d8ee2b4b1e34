"""UniVLA's prompt and token layout: the tokenizer extended with <PAD> and <ACT_k>, the labels, the action tokens."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from glad_train.data import (
    ACT_TOKENS,
    BinnedActions,
    Collate,
    ColumnCodes,
    LatentActions,
    UniVLATokenizer,
    byte_tokenizer,
    load_tokenizer,
    prompt_for,
    sample_ids,
)
from glad_train.errors import ConfigError
from glad_train.model import IGNORE_INDEX
from tests.train.conftest import small_llama_tokenizer

INSTRUCTION = "Pick up the cup"
CODES = [3, 0, 15, 7]


def test_prompt_is_univlas():
    assert prompt_for("Put the Red block in the BOWL.") == (
        "In: What action should the robot take to put the red block in the bowl.?\nOut: ")


def test_llama2_sized_tokenizer_gets_univlas_ids():
    tok = UniVLATokenizer(small_llama_tokenizer(32000), "llama-2-sized")
    assert (tok.bos_id, tok.eos_id, tok.pad_id) == (1, 2, 32000)
    assert tok.act_ids == tuple(range(32001, 32017))
    assert tok.size == 32017 and tok.bins_start == 31744  # OpenVLA's bins: the last 256 of LLaMA-2's ids


def test_sample_layout_is_the_tokenized_univla_string():
    """Our ids equal tokenizing UniVLA's whole training string, ACT tokens and </s> included; labels on the last 5."""
    hf = small_llama_tokenizer()
    tok = UniVLATokenizer(hf, "small")
    actions = LatentActions(ColumnCodes("codes"), tok.act_ids)
    action_ids = actions.token_ids(0, {"codes": torch.tensor(CODES)}).tolist()
    input_ids, labels = sample_ids(tok.prompt_ids(INSTRUCTION), action_ids, tok.eos_id)

    whole = prompt_for(INSTRUCTION) + "".join(ACT_TOKENS[c] for c in CODES) + "</s>"
    assert input_ids == hf(whole, add_special_tokens=True).input_ids
    assert input_ids[0] == tok.bos_id and input_ids[-5:] == [tok.act_ids[c] for c in CODES] + [tok.eos_id]
    assert labels[-5:] == input_ids[-5:] and set(labels[:-5]) == {IGNORE_INDEX}
    assert len(labels) == len(input_ids)

    batch = Collate(tok.pad_id)([
        {"pixels": torch.zeros(3, 2, 2, dtype=torch.uint8), "input_ids": torch.tensor(ids), "labels": torch.tensor(lab),
         "index": i, "episode": 0}
        for i, (ids, lab) in enumerate([(input_ids, labels), (input_ids[:-2], labels[:-2])])
    ])
    assert batch["input_ids"][1, -2:].tolist() == [tok.pad_id] * 2
    assert batch["labels"][1, -2:].tolist() == [IGNORE_INDEX] * 2
    assert batch["attention_mask"].sum(1).tolist() == [len(input_ids), len(input_ids) - 2]


def test_byte_tokenizer_keeps_llamas_special_and_byte_ids():
    tok = load_tokenizer(None)
    assert (tok.bos_id, tok.eos_id, tok.pad_id, tok.act_ids[0], tok.act_ids[-1]) == (1, 2, 515, 516, 531)
    assert tok.bins_start == 259 and tok.size == 532
    assert tok.prompt_ids("a b") == [1] + [3 + b for b in prompt_for("a b").encode()]


def test_extending_twice_changes_nothing(tmp_path):
    """A tokenizer saved already extended (as UniVLA's processor saves it) keeps its ids."""
    first = UniVLATokenizer(byte_tokenizer(), "bytes")
    first._tokenizer.save_pretrained(tmp_path)
    again = load_tokenizer(str(tmp_path))
    assert (again.pad_id, again.act_ids, again.size) == (first.pad_id, first.act_ids, first.size)


def test_act_ids_not_right_after_pad_are_refused():
    hf = byte_tokenizer()
    hf.add_special_tokens({"pad_token": "<PAD>"})
    hf.add_special_tokens({"additional_special_tokens": ["<other>"]})  # between <PAD> and where <ACT_0> belongs
    with pytest.raises(ConfigError, match="UniVLA's follow <PAD>"):
        UniVLATokenizer(hf, "bytes + <other>")


def test_a_missing_tokenizer_folder_is_one_error(tmp_path):
    with pytest.raises(ConfigError, match="cannot load a tokenizer"):
        load_tokenizer(str(tmp_path / "absent"))


def test_latent_codes_are_checked():
    actions = LatentActions(ColumnCodes("codes"), tuple(range(516, 532)))
    assert actions.token_ids(7, {"codes": np.array(CODES)}).tolist() == [519, 516, 531, 523]
    for bad in ([1, 2, 3], [1, 2, 3, 16], [0.5, 1, 2, 3], [-1, 0, 0, 0]):
        with pytest.raises(ConfigError, match="frame 7: latent actions are 4 integer codes in 0..15"):
            actions.token_ids(7, {"codes": np.array(bad)})
    with pytest.raises(ConfigError, match="no column 'codes'"):
        actions.token_ids(7, {"action": np.zeros(7)})


def test_uniform_bins_between_bounds_clip_and_round_trip():
    actions = BinnedActions("action", bins_start=259, low=(-1.0, 0.0), high=(1.0, 2.0))
    ids = actions.encode(np.array([-1.0, 2.0]))
    assert ids.tolist() == [259, 259 + 255]
    assert actions.encode(np.array([-5.0, 9.0])).tolist() == ids.tolist()
    values = np.array([0.3, 1.1])
    assert np.all(np.abs(actions.decode(actions.encode(values)) - values) <= np.array([2 / 256, 2 / 256]) / 2 + 1e-9)
    assert actions.token_ids(0, {"action": torch.tensor([0.0, 1.0])}).tolist() == [259 + 128, 259 + 128]
