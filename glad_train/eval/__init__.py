"""Evaluating a post-trained policy in LIBERO as UniVLA's evaluation does: its image path (``policy_image``), its
action ensembling (``ActionEnsemble``), the policy (``LiberoPolicy``) and the evaluation run (``evaluate``).

Each name is loaded from its submodule on first use: ``glad-train eval`` checks its options before torch is imported.
"""

from featcache import lazy_exports

_EXPORTS = {
    "ActionEnsemble": "ensemble",
    "env_gripper": "ensemble",
    "policy_image": "image",
    "LiberoPolicy": "policy",
    "Sampling": "policy",
    "EvalOptions": "run",
    "EvalResult": "run",
    "evaluate": "run",
    "LiberoEnv": "env",
    "SUITES": "suites",
}

__getattr__, __all__ = lazy_exports(__name__, _EXPORTS)
