"""Numbers that describe an array's rows, to compare runs and teachers at a glance: for patch features, the token
norm, the channels' means and spreads, and how much of the variance the first principal components hold; for
latent-action codes, how the codebook is used. Computed on a few recorded rows spread over the store's shards."""

from __future__ import annotations

import numpy as np

from featcache.preview import recorded_rows_sample
from featcache.store import FeatureStore

__all__ = ["PCA_COMPONENTS", "array_statistics", "is_patch_array"]

PCA_COMPONENTS = 3


def is_patch_array(store: FeatureStore) -> bool:
    """Whether the array's rows are tokens of features (``[patch, channel]``), which a PCA picture can show."""
    return store.layout.kind.dimension_names[1:] == ("patch", "channel")


def _patch_statistics(rows: np.ndarray) -> dict:
    tokens = rows.reshape(-1, rows.shape[-1]).astype(np.float64)
    norms = np.linalg.norm(tokens, axis=1)
    means, spreads = tokens.mean(axis=0), tokens.std(axis=0)
    centred = tokens - means
    singular = np.linalg.svd(centred, compute_uv=False)
    variance = singular**2 / max(float((singular**2).sum()), 1e-30)
    return {
        "token_norm": {"mean": float(norms.mean()), "std": float(norms.std())},
        "channel_mean": {"mean": float(means.mean()), "std": float(means.std()), "max_abs": float(np.abs(means).max())},
        "channel_std": {"mean": float(spreads.mean()), "min": float(spreads.min()), "max": float(spreads.max())},
        "pca_variance": [float(v) for v in variance[:PCA_COMPONENTS]],
    }


def _code_statistics(rows: np.ndarray) -> dict:
    codes = rows.astype(np.int64).ravel()
    counts = np.bincount(codes)
    used = counts[counts > 0] / len(codes)
    return {"codes_used": int((counts > 0).sum()), "entropy_bits": float(-(used * np.log2(used)).sum())}


def array_statistics(store: FeatureStore, camera: str, frames: int = 64) -> dict:
    """Statistics of up to ``frames`` recorded rows of ``camera``, spread over its shards; ``{"frames": 0}`` where
    none is written yet."""
    rows = recorded_rows_sample(store, camera, frames)
    if not rows:
        return {"frames": 0}
    stacked = np.stack([rows[i] for i in sorted(rows)])
    described = _patch_statistics(stacked) if is_patch_array(store) else _code_statistics(stacked)
    return {"frames": len(rows), **described}
