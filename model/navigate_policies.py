"""Registers the learned policies with `splineformer navigate` (hardware/sim/trials.py loads this module).

- "splineformer": the shape model on the rendered frames of both views, then the spline policy
  (no ground truth in the loop). Checkpoints: `--policy-checkpoint` (default static/policy_splineformer.*)
  and `--checkpoint` for the shape model (default static/splineformer_small.*).
- "image-bc": the image-only CNN baseline (default static/policy_image_bc.*).
"""

from __future__ import annotations

import argparse

from hardware.sim.trials import register_policy


def _threads() -> None:
    import torch

    torch.set_num_threads(1)


def _splineformer(args: argparse.Namespace, env):
    from model.policy_agents import SplineAgent

    _threads()
    return SplineAgent.load(getattr(args, "policy_checkpoint", None), getattr(args, "checkpoint", None))


def _image_bc(args: argparse.Namespace, env):
    from model.policy_agents import ImageBCAgent

    _threads()
    return ImageBCAgent.load(getattr(args, "policy_checkpoint", None))


register_policy("splineformer", _splineformer, needs_images=True)
register_policy("image-bc", _image_bc, needs_images=True)
