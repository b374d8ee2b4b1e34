"""UniVLA's fixed sizes and indices, torch-free: what the data layer (and its spawned DataLoader workers) needs of the
student without importing it."""

__all__ = ["IGNORE_INDEX", "IMAGE_SIZE", "IMAGE_START", "PATCH_GRID"]

IGNORE_INDEX = -100  # the label of the image positions: cross-entropy skips them
IMAGE_SIZE = 224
IMAGE_START = 1  # the image tokens sit right after BOS
PATCH_GRID = (16, 16)  # 224 px through the towers' 14 px patches (timm's ids fix the patch size; overrides cannot)
