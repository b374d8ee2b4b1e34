"""docs/training.md explains the student, the objective, the presets, the saved layout and every option of
`glad-train pretrain`."""

from __future__ import annotations

from pathlib import Path

from glad_train.cli import pretrain

DOC = Path(__file__).resolve().parents[2] / "docs" / "training.md"


def test_docs_cover_objective_presets_and_options():
    text = DOC.read_text()
    for needle in ("L = CE(a, </s>) + λ", "--align-layer", "hidden_states[k]", "after** the final RMSNorm",
                   "univla-7b", "tiny", "2176", "4096", "16x16 = 256", "5e-7", "<PAD>` = 32000", "`<ACT_k>` = 32001",
                   "manifest.json", "model.safetensors.index.json", "torchrun", "fully_shard", "MixedPrecisionPolicy",
                   "Memory plan", "7,541,237,184", "extrapolated", "samples/s"):
        assert needle in text, needle
    for param in pretrain.params:
        for flag in param.opts + param.secondary_opts:
            assert flag in text, flag


def test_the_posttraining_doc_covers_every_option_and_the_export():
    from glad_train.cli import posttrain

    text = (DOC.parent / "posttraining.md").read_text()
    for needle in ("12,640,340", "lm_head", "dataset_statistics.json", "action_decoder.pt", "adapter/",
                   "run_libero_eval.py", "--lam-window 12", "3.5e-4", "3.5e-5"):
        assert needle in text, needle
    pretrain_flags = {flag for param in pretrain.params for flag in param.opts + param.secondary_opts}
    for param in posttrain.params:
        for flag in param.opts + param.secondary_opts:
            assert flag in text or flag in pretrain_flags, flag
