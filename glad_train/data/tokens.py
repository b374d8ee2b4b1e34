"""Text tokens as UniVLA lays them out: its prompt, and LLaMA-2's tokenizer extended as UniVLA extends it.

A sample is ``[BOS] + "In: What action should the robot take to {instruction}?\\nOut: " + action tokens + [</s>]``
with labels on the action tokens and ``</s>`` only: UniVLA's ``RLDSBatchTransformLatentAction`` (OpenVLA's
``RLDSBatchTransform`` with binned actions is the same layout). UniVLA builds the string with Prismatic's
``PurePromptBuilder`` and tokenizes it whole (``add_special_tokens=True``); the action tokens and ``</s>`` are
special tokens, which a tokenizer splits out before tokenizing the text between them, so the prompt's ids followed
by the action ids and ``</s>``'s id are the same ids (a test checks it) and the prompt is tokenized once per task.

The tokenizer: Prismatic adds ``<PAD>`` as the pad token (32000 on LLaMA-2's 32000 ids), UniVLA then adds
``<ACT_0>`` … ``<ACT_15>`` as additional special tokens (32001–32016); the model's vocabulary is padded to 32064.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

from glad_train.constants import IGNORE_INDEX
from glad_train.errors import ConfigError

__all__ = ["ACT_TOKENS", "NUM_BINS", "NUM_CODES", "PAD_TOKEN", "PROMPT", "UniVLATokenizer", "byte_tokenizer",
           "load_tokenizer", "prompt_for", "sample_ids"]

PROMPT = "In: What action should the robot take to {instruction}?\nOut: "
PAD_TOKEN = "<PAD>"
NUM_CODES = 16  # UniVLA's latent-action codebook
ACT_TOKENS = tuple(f"<ACT_{code}>" for code in range(NUM_CODES))
NUM_BINS = 256  # OpenVLA's action bins: they take over the 256 ids before <PAD>, the least used ones


HISTORY_PROMPT = "In: What action should the robot take to {instruction}? History action {history}\nOut: "


def prompt_for(instruction: str, history: tuple[int, ...] = ()) -> str:
    """UniVLA's prompt: the instruction lower-cased and otherwise as it is (a final period stays), as its RLDS
    transform makes it, so a checkpoint trained by UniVLA sees the text it was trained on. ``history``: the previous
    step's latent-action codes, as UniVLA's post-training prompt gives them (``RLDSBatchTransformLIBERO_withHis``)."""
    if history:
        return HISTORY_PROMPT.format(instruction=instruction.lower(), history="".join(ACT_TOKENS[c] for c in history))
    return PROMPT.format(instruction=instruction.lower())


def sample_ids(prompt_ids: list[int], action_ids: list[int], eos_id: int) -> tuple[list[int], list[int]]:
    """``input_ids`` and ``labels`` of one sample: labels only on the action tokens and the closing ``</s>``."""
    targets = [*action_ids, eos_id]
    return [*prompt_ids, *targets], [IGNORE_INDEX] * len(prompt_ids) + targets


class UniVLATokenizer:
    """A Hugging Face tokenizer extended with ``<PAD>`` and the ``<ACT_k>`` tokens, as UniVLA extends LLaMA-2's.

    Extending is idempotent (a tokenizer saved with UniVLA's processor already has them). The ``<ACT_k>`` ids must
    follow ``<PAD>`` directly, as they do in UniVLA's release: a tokenizer with other added tokens would map the
    codes onto embedding rows the checkpoint trained for something else, so it is refused.
    """

    def __init__(self, tokenizer: Any, name: str) -> None:
        tokenizer.add_special_tokens({"pad_token": PAD_TOKEN})
        tokenizer.add_special_tokens({"additional_special_tokens": list(ACT_TOKENS)})
        self._tokenizer = tokenizer
        self.name = name
        if tokenizer.bos_token_id is None or tokenizer.eos_token_id is None:
            raise ConfigError(f"tokenizer {name} has no BOS or no EOS token; UniVLA's sequences need both")
        self.bos_id = int(tokenizer.bos_token_id)
        self.eos_id = int(tokenizer.eos_token_id)
        self.pad_id = int(tokenizer.pad_token_id)
        self.act_ids = tuple(int(i) for i in tokenizer.convert_tokens_to_ids(list(ACT_TOKENS)))
        expected = tuple(range(self.pad_id + 1, self.pad_id + 1 + NUM_CODES))
        if self.act_ids != expected:
            raise ConfigError(
                f"tokenizer {name}: <ACT_0>..<ACT_15> are ids {self.act_ids[0]}..{self.act_ids[-1]}, UniVLA's follow "
                f"<PAD> ({self.pad_id}) at {expected[0]}..{expected[-1]}; use LLaMA-2's tokenizer without added tokens"
            )
        self.size = len(tokenizer)

    @property
    def fingerprint(self) -> str:
        """sha256 of what the tokenizer does (its vocabulary, merges, normalisation and special tokens), not of
        where it was loaded from: a resumed run must tokenize as its checkpoint did, from wherever."""
        backend = getattr(self._tokenizer, "backend_tokenizer", None)
        # A tokenizer without the Rust backend (sentencepiece) is fingerprinted by its vocabulary alone.
        text = backend.to_str() if backend is not None else json.dumps(sorted(self._tokenizer.get_vocab().items()))
        return "sha256:" + hashlib.sha256(text.encode()).hexdigest()

    @property
    def bins_start(self) -> int:
        """Id of action bin 0: the bins are the ``NUM_BINS`` ids just before ``<PAD>`` (OpenVLA's last 256)."""
        return self.pad_id - NUM_BINS

    def prompt_ids(self, instruction: str, history: tuple[int, ...] = ()) -> list[int]:
        """``[BOS]`` and the prompt's ids: what LLaMA-2's tokenizer gives for the prompt with special tokens (the
        history's ``<ACT_k>`` among them)."""
        return [self.bos_id, *self._tokenizer.encode(prompt_for(instruction, history), add_special_tokens=False)]


def byte_tokenizer() -> Any:
    """The tiny preset's tokenizer, which needs no files: LLaMA-2's first ids (``<unk>`` 0, ``<s>`` 1, ``</s>`` 2,
    its byte-fallback tokens ``<0x00>`` … ``<0xFF>`` 3–258) and no merges, so text is its UTF-8 bytes; then 256 ids
    that no text produces (259–514), the rarely used tail that OpenVLA's bins take over. Extended: ``<PAD>`` 515,
    ``<ACT_k>`` 516–531."""
    from tokenizers import Tokenizer, decoders, models
    from transformers import PreTrainedTokenizerFast

    vocab = {"<unk>": 0, "<s>": 1, "</s>": 2} | {f"<0x{byte:02X}>": 3 + byte for byte in range(256)}
    vocab |= {f"<unused_{k}>": 259 + k for k in range(NUM_BINS)}
    backend = Tokenizer(models.BPE(vocab=vocab, merges=[], unk_token="<unk>", byte_fallback=True))
    backend.decoder = decoders.Sequence([decoders.ByteFallback(), decoders.Fuse()])
    return PreTrainedTokenizerFast(tokenizer_object=backend, bos_token="<s>", eos_token="</s>", unk_token="<unk>")


def load_tokenizer(path: str | None) -> UniVLATokenizer:
    """The tokenizer at ``path`` (a local folder), or the byte tokenizer without one; extended as UniVLA's."""
    if path is None:
        return UniVLATokenizer(byte_tokenizer(), "bytes (built in)")
    from transformers import AutoTokenizer

    try:
        tokenizer = AutoTokenizer.from_pretrained(path, local_files_only=True)
    except Exception as err:  # transformers raises OSError, ValueError… depending on what is missing
        raise ConfigError(f"cannot load a tokenizer from {path}: {' '.join(str(err).split())}") from err
    return UniVLATokenizer(tokenizer, path)
