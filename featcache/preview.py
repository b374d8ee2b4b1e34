"""A picture of a store: a few frames beside a PCA-to-RGB rendering of their teacher features (any array of patch
tokens: VGGT's, Pi3's)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from featcache.errors import BadInputError, StoreError
from featcache.sources import SourceSpec, open_source
from featcache.sources.base import segments
from featcache.store import FeatureStore

__all__ = ["features_to_rgb", "recorded_rows_sample", "render_preview"]


def features_to_rgb(features: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    """``[k, Np, D]`` → ``[k, rows, cols, 3]`` uint8: the first three principal components over all patches."""
    flat = features.reshape(-1, features.shape[-1]).astype(np.float64)
    centred = flat - flat.mean(axis=0)
    _, _, components = np.linalg.svd(centred, full_matrices=False)
    projected = centred @ components[:3].T
    low, high = np.percentile(projected, 1, axis=0), np.percentile(projected, 99, axis=0)
    scaled = np.clip((projected - low) / np.maximum(high - low, 1e-9), 0, 1)
    return (scaled * 255).astype(np.uint8).reshape(features.shape[0], *grid, 3)


def recorded_rows_sample(store: FeatureStore, camera: str, count: int) -> dict[int, np.ndarray]:
    """Up to ``count`` valid rows spread over the camera's recorded shards, verified, published or not: a preview
    is for looking at a store while it is being made too. Reads at most ``count`` shards."""
    done = sorted(store.done_shards(camera, refresh=True))
    chosen = sorted({done[i] for i in np.linspace(0, len(done) - 1, min(count, len(done))).round().astype(int)})
    rows = {}
    encoding, state = store.layout.encoding, store.book.encoding_state(camera)
    for shard in chosen if done else ():
        record, stored = store.recorded_rows(camera, shard)
        finite = np.flatnonzero(~encoding.invalid_rows(stored))
        picked = finite[np.linspace(0, len(finite) - 1, min(len(finite), -(-count // len(chosen)))).astype(int)]
        # Only the rows picked are decoded (an int8 shard's decode is a rotation per row).
        for offset, values in zip(picked, encoding.decode(stored[picked], state), strict=True):
            rows[record.start + int(offset)] = values
    return rows


_CAPTION_HEIGHT = 18


def _caption(text: str, width: int) -> np.ndarray:
    """A white strip ``width`` pixels wide holding ``text`` in black, shrunk to fit."""
    strip = np.full((_CAPTION_HEIGHT, width, 3), 255, dtype=np.uint8)
    scale = 0.4
    text_width = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0]
    if text_width > width - 4:
        scale *= (width - 4) / text_width
    cv2.putText(strip, text, (2, _CAPTION_HEIGHT - 5), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)
    return strip


def render_preview(store: FeatureStore, out: str | Path, frames: int = 4, camera: str | None = None) -> Path:
    """Write a PNG: a title (camera, array, teacher), then one row per frame under its caption (global frame index,
    episode, position in the episode): the decoded frame on the left, its features' PCA on the right."""
    if frames < 1:
        raise BadInputError(f"--frames must be >= 1, got {frames}")
    camera = camera or store.cameras[0]
    written = recorded_rows_sample(store, store._camera(camera), frames)
    if not written:
        raise StoreError(f"store {store.path} has no written shard for camera {camera}")
    indices = sorted(written)
    picks = [indices[i] for i in np.linspace(0, len(indices) - 1, min(frames, len(indices))).round().astype(int)]
    source = open_source(SourceSpec.from_provenance(store.provenance.dataset))
    colours = features_to_rgb(np.stack([written[i] for i in picks]), tuple(store.provenance.teacher.params["grid"]))
    rows = []
    for frame_index, colour in zip(picks, colours, strict=True):
        (segment,) = segments(source.info.episodes, frame_index, frame_index + 1)
        image = source.frames(camera, segment.episode, segment.first, segment.stop)[0]
        pca = cv2.resize(colour, (image.shape[1], image.shape[0]), interpolation=cv2.INTER_NEAREST)
        row = np.concatenate([image, pca], axis=1)
        caption = f"frame {frame_index} (episode {segment.episode.index}, #{segment.first})"
        rows.append(np.concatenate([_caption(caption, row.shape[1]), row], axis=0))
    title = f"{camera}: frame | {store.layout.array} PCA ({store.provenance.teacher.name})"
    picture = np.concatenate([_caption(title, rows[0].shape[1]), *rows], axis=0)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), cv2.cvtColor(picture, cv2.COLOR_RGB2BGR)):
        raise StoreError(f"cannot write {out}")
    return out
