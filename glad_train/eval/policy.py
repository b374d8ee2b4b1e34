"""The post-trained policy as UniVLA's LIBERO evaluation runs it (``run_libero_eval.py``: ``get_vla_action`` and
``predict_latent_action``), batched over episodes: N frames of N episodes, one forward pass for all.

One step, per episode: the image (``policy_image``: rotation, JPEG round trip, TensorFlow's Lanczos-3 resize, the
centre crop when the policy trained with augmentation); UniVLA's prompt with the previous step's four latent-action
tokens as history (``prompt_ids``: its ``...Out:`` followed by the token 29871 is LLaMA's tokenization of ``Out: ``);
four tokens generated (sampled with temperature 0.75 and top-p 0.9, as ``generate(do_sample=True)`` processes the
float32 logits, from the episode's own generator; or greedy), with a KV cache as ``generate`` runs it; the decoder
(float32) on the last layer's states, as UniVLA's evaluation slices them (``protocol.LATENT_READINGS``); the chunk
ensembled, unnormalised and the gripper mapped (``ActionEnsemble``).

Episodes of different prompt lengths share the pass left-padded, with positions counted from each one's BOS, so an
episode's computation is the one it has alone, up to floating-point summation order; its sampling draws from its own
generator on the CPU, so its tokens do not depend on which episodes it shares a batch with.
"""

from __future__ import annotations

import inspect
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from transformers import LlamaForCausalLM

from glad_train.eval.ensemble import ActionEnsemble
from glad_train.eval.errors import EvalConfigError
from glad_train.eval.export import PolicyExport, Statistics, read_export
from glad_train.eval.image import policy_image
from glad_train.eval.protocol import LATENT_READINGS, PRECISIONS
from glad_train.model.action_decoder import load_action_decoder
from glad_train.model.univla import load_univla, pixel_values

__all__ = ["LiberoPolicy", "Sampling"]

LATENT_TOKENS = 4
DTYPES = {"bf16": torch.bfloat16, "fp32": torch.float32}
# transformers 5 renamed the KV cache's argument and output field (``past_key_values`` → ``cache``).
CACHE = "cache" if "cache" in inspect.signature(LlamaForCausalLM.forward).parameters else "past_key_values"


@dataclass(frozen=True)
class Sampling:
    """UniVLA's ``generate(do_sample=True, temperature=0.75, top_p=0.9)``; ``greedy``: argmax instead."""

    greedy: bool = False
    temperature: float = 0.75
    top_p: float = 0.9

    def choose(self, logits: torch.Tensor, generators: Sequence[torch.Generator]) -> list[int]:
        """One token per row of ``[N, V]`` logits, as transformers' temperature and top-p warpers then
        ``multinomial`` pick it, row i from ``generators[i]`` (on the CPU)."""
        logits = logits.detach().to("cpu", torch.float32)
        if self.greedy:
            return logits.argmax(-1).tolist()
        scores = logits / self.temperature
        ordered, order = torch.sort(scores, descending=False)
        remove_sorted = ordered.softmax(-1).cumsum(-1) <= 1 - self.top_p
        remove_sorted[..., -1:] = False  # min_tokens_to_keep
        scores = scores.masked_fill(remove_sorted.scatter(1, order, remove_sorted), -float("inf"))
        probs = scores.softmax(-1)
        return [int(torch.multinomial(probs[i], 1, generator=g)) for i, g in enumerate(generators)]


@dataclass
class EpisodeState:
    """One episode's history codes, ensembling buffer and sampling generator."""

    ensemble: ActionEnsemble
    generator: torch.Generator
    history: tuple[int, ...] = ()
    codes: list[tuple[int, ...]] = field(default_factory=list)  # each step's generated history codes


def _episode_generator(seed: int) -> torch.Generator:
    generator = torch.Generator()
    generator.manual_seed(seed)
    return generator


class LiberoPolicy:
    """``reset()`` per episode, ``act(frames, instructions)`` per step → the env's actions ``[N, 7]``.

    Build with :meth:`load`. Slots: ``reset(seeds)`` starts ``len(seeds)`` episodes (slot i with seed i); ``start``
    restarts one slot; ``act(..., slots=)`` steps some of them. ``last_images``: the policy images of the last
    ``act`` (what rollout videos show).
    """

    def __init__(self, export: PolicyExport, model: torch.nn.Module, decoder: torch.nn.Module, device: torch.device,
                 *, center_crop: bool, sampling: Sampling, latent_reading: str, statistics: Statistics) -> None:
        if latent_reading not in LATENT_READINGS:
            raise EvalConfigError(f"--latent-reading must be one of {', '.join(LATENT_READINGS)}, "
                                  f"got {latent_reading!r}")
        self.export, self.model, self.decoder, self.device = export, model, decoder, device
        self.center_crop, self.sampling, self.latent_reading = center_crop, sampling, latent_reading
        self.statistics = statistics
        self.tokenizer = export.tokenizer
        self.act_start = self.tokenizer.act_ids[0]
        self.episodes: list[EpisodeState] = []
        self.last_images: list[np.ndarray] = []
        self.reset()

    @classmethod
    def load(cls, folder: str | Path, device: str = "cpu", precision: str = "auto", *, center_crop: bool | None = None,
             greedy: bool = False, latent_reading: str = "evaluation", suite: str | None = None,
             export: PolicyExport | None = None) -> LiberoPolicy:
        """The export at ``folder`` on ``device`` in ``precision`` (auto: bf16 on CUDA, as UniVLA runs it; fp32 on
        the CPU). ``center_crop``: default as the export's training augmentation. ``suite``: whose statistics the
        actions are unnormalised with (default: the file's only key)."""
        export = export or read_export(folder)
        target = torch.device(("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" else device)
        precision = ("bf16" if target.type == "cuda" else "fp32") if precision == "auto" else precision
        if precision not in DTYPES:
            raise EvalConfigError(f"--precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
        model = load_univla(export.folder, dtype=DTYPES[precision]).to(target).eval()
        decoder = load_action_decoder(export.folder / "action_decoder.pt", export.window).to(target).eval()
        statistics = export.statistics_for(suite, suite) if suite else export.statistics_for("", "")
        crop = export.trained_with_augmentation if center_crop is None else center_crop
        return cls(export, model, decoder, target, center_crop=crop, sampling=Sampling(greedy=greedy),
                   latent_reading=latent_reading, statistics=statistics)  # fmt: skip

    # ── episodes ───────────────────────────────────────────────────────────────────────────────────────────────
    def reset(self, seeds: Sequence[int] = (0,), statistics: Statistics | None = None) -> None:
        """Start ``len(seeds)`` new episodes (their history and ensembling empty), slot i sampling from seed i."""
        self.episodes = [self._new_episode(seed, statistics) for seed in seeds]

    def start(self, slot: int, seed: int, statistics: Statistics | None = None) -> None:
        """Start a new episode in ``slot`` (the slots before it made first, where there are fewer)."""
        while len(self.episodes) <= slot:
            self.episodes.append(self._new_episode(seed, statistics))
        self.episodes[slot] = self._new_episode(seed, statistics)

    def _new_episode(self, seed: int, statistics: Statistics | None) -> EpisodeState:
        stats = statistics or self.statistics
        return EpisodeState(ActionEnsemble(self.export.window, q01=stats.q01, q99=stats.q99, mask=stats.mask),
                            _episode_generator(seed))  # fmt: skip

    # ── one step ───────────────────────────────────────────────────────────────────────────────────────────────
    @torch.inference_mode()
    def act(self, frames: Sequence[np.ndarray] | np.ndarray, instructions: Sequence[str],
            slots: Sequence[int] | None = None) -> np.ndarray:
        """The env's action ``[N, 7]`` for each slot's ``agentview_image`` (``[H, W, 3]`` uint8, as LIBERO renders
        it) and task instruction; ``slots`` default to 0..N-1."""
        slots = list(range(len(frames))) if slots is None else list(slots)
        if not len(slots) == len(frames) == len(instructions):
            raise ValueError(f"{len(frames)} frames, {len(instructions)} instructions and {len(slots)} slots differ")
        images = [policy_image(np.asarray(frame), center_crop=self.center_crop) for frame in frames]
        self.last_images = images
        chunks = self.chunks(images, instructions, slots)
        actions = []
        for slot, chunk in zip(slots, chunks, strict=True):
            actions.append(self.episodes[slot].ensemble.add(chunk))
        return np.stack(actions)

    def chunks(self, images: Sequence[np.ndarray], instructions: Sequence[str], slots: Sequence[int]) -> np.ndarray:
        """The decoder's ``[N, window, 7]`` chunks in [-1, 1] for policy images (``[224, 224, 3]`` uint8); each
        slot's history moves on to the codes generated now."""
        episodes = [self.episodes[s] for s in slots]
        prompts = [self.tokenizer.prompt_ids(text, e.history) for text, e in zip(instructions, episodes, strict=True)]
        pixels = pixel_values(torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2)).to(self.device)
        generated, latent, visual = self._generate(pixels, prompts, [e.generator for e in episodes])
        with torch.autocast(self.device.type, enabled=False):
            chunk = self.decoder(latent.float(), visual.float())
        for episode, tokens in zip(episodes, generated, strict=True):
            codes = tuple(t - self.act_start for t in tokens if 0 <= t - self.act_start < len(self.tokenizer.act_ids))
            episode.history = codes[-LATENT_TOKENS:]
            episode.codes.append(episode.history)
        return chunk.cpu().double().numpy()

    def _generate(self, pixels: torch.Tensor, prompts: list[list[int]], generators: list[torch.Generator]
                  ) -> tuple[list[list[int]], torch.Tensor, torch.Tensor]:
        """Four tokens per row, generated with a KV cache; the decoder's latent ``[N, 4, H]`` and visual
        ``[N, Np, H]`` inputs."""
        model, lm = self.model, self.model.language_model
        features = model.projector(model.patch_features(pixels))
        embed = lm.get_input_embeddings()
        features = features.to(embed.weight.dtype)
        patches = features.shape[1]
        lengths = [len(p) + patches for p in prompts]
        total = max(lengths)
        rows, pad = [], []
        for i, prompt in enumerate(prompts):
            ids = embed(torch.tensor(prompt, device=self.device))
            row = torch.cat([ids[:1], features[i], ids[1:]])
            pad.append(total - len(row))
            rows.append(torch.cat([row.new_zeros(pad[-1], row.shape[-1]), row]))
        embeds = torch.stack(rows)
        offsets = torch.tensor(pad, device=self.device)
        shifted = torch.arange(total, device=self.device)[None] - offsets[:, None]
        positions, mask = shifted.clamp(min=0), (shifted >= 0).long()
        out = lm(inputs_embeds=embeds, attention_mask=mask, position_ids=positions, use_cache=True,
                 output_hidden_states=True)  # fmt: skip
        last = out.hidden_states[-1]
        visual = torch.stack([last[i, pad[i] : pad[i] + patches] for i in range(len(prompts))])
        states, generated = [last[:, -1]], [[] for _ in prompts]
        past, logits = getattr(out, CACHE), out.logits[:, -1]
        steps = LATENT_TOKENS + (self.latent_reading == "training-consistent")
        for step in range(steps):
            if step < LATENT_TOKENS:
                tokens = self.sampling.choose(logits, generators)
                for row, token in zip(generated, tokens, strict=True):
                    row.append(token)
            if step == steps - 1:
                break
            mask = torch.cat([mask, mask.new_ones(len(prompts), 1)], dim=1)
            positions = positions[:, -1:] + 1
            ids = torch.tensor([row[-1] for row in generated], device=self.device)[:, None]
            out = lm(inputs_embeds=embed(ids), attention_mask=mask, position_ids=positions, use_cache=True,
                     output_hidden_states=True, **{CACHE: past})  # fmt: skip
            past, logits = getattr(out, CACHE), out.logits[:, -1]
            states.append(out.hidden_states[-1][:, -1])
        latent = torch.stack(states[-LATENT_TOKENS:], dim=1)
        return generated, latent, visual
