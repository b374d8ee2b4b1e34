"""Evaluating a post-trained policy as UniVLA's LIBERO evaluation does: its image path (``policy_image``), its
action ensembling (``ActionEnsemble``)."""

from glad_train.eval.ensemble import ActionEnsemble, env_gripper
from glad_train.eval.image import policy_image

__all__ = ["ActionEnsemble", "env_gripper", "policy_image"]
