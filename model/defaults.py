"""The checkpoints shipped in static/ that every command loads when none is named (the one place that knows them).

Built on common.paths.STATIC_DIR, so they resolve in a checkout and in a regular install alike.
"""

from __future__ import annotations

from common.paths import STATIC_DIR

SHAPE_CHECKPOINT = STATIC_DIR / "splineformer_small.safetensors"  # the SplineFormer shape model
UNET_CHECKPOINT = STATIC_DIR / "unet_baseline.safetensors"  # the U-Net segmentation baseline (`evaluate --baseline`)
SPLINE_POLICY_CHECKPOINT = STATIC_DIR / "policy_splineformer.safetensors"  # `navigate --policy splineformer`
IMAGE_BC_POLICY_CHECKPOINT = STATIC_DIR / "policy_image_bc.safetensors"  # `navigate --policy image-bc`
