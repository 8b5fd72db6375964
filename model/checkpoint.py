"""Checkpoints: weights in safetensors, config in a JSON file beside them (`x.safetensors` + `x.json`).

The JSON holds everything needed to rebuild the network without the code's defaults:
`{"model": "splineformer" | "unet", "config": {...every field...}, "meta": {...}}`.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from torch import nn

FORMAT_VERSION = 1


def config_path(weights_path: Path) -> Path:
    return Path(weights_path).with_suffix(".json")


def _build(kind: str, config: dict) -> nn.Module:
    if kind == "splineformer":
        from model.shape.network import SplineFormer, SplineFormerConfig

        return SplineFormer(SplineFormerConfig.from_dict(config))
    if kind == "unet":
        from model.shape.unet import UNet, UNetConfig

        return UNet(UNetConfig.from_dict(config))
    raise ValueError(f"unknown model kind {kind!r} (expected 'splineformer' or 'unet')")


def model_kind(model: nn.Module) -> str:
    name = type(model).__name__
    if name == "SplineFormer":
        return "splineformer"
    if name == "UNet":
        return "unet"
    raise ValueError(f"cannot checkpoint a {name}")


def save_checkpoint(path: Path | str, model: nn.Module, meta: dict | None = None) -> Path:
    """Write `path` (.safetensors) and its JSON; files are written to temporaries first, then renamed."""
    from safetensors.torch import save_file

    path = Path(path)
    if path.suffix != ".safetensors":
        raise ValueError(f"checkpoint path must end in .safetensors, got {path}")
    path.parent.mkdir(parents=True, exist_ok=True)
    model = getattr(model, "module", model)  # unwrap DDP
    state = {name: tensor.detach().to("cpu").contiguous() for name, tensor in model.state_dict().items()}
    document = {
        "format_version": FORMAT_VERSION,
        "model": model_kind(model),
        "config": model.config.to_dict(),
        "meta": meta or {},
    }
    tmp_weights = path.with_name(path.name + ".tmp")
    tmp_json = config_path(path).with_name(config_path(path).name + ".tmp")
    save_file(state, str(tmp_weights), metadata={"model": document["model"]})
    tmp_json.write_text(json.dumps(document, indent=2, sort_keys=True) + "\n")
    tmp_weights.chmod(0o644)  # readable like any other repository file
    tmp_weights.replace(path)
    tmp_json.replace(config_path(path))
    return path


def read_config(path: Path | str) -> dict:
    """The JSON document beside a checkpoint (clear errors for a missing or broken file)."""
    json_path = config_path(Path(path))
    if not json_path.is_file():
        raise FileNotFoundError(f"checkpoint config {json_path} not found (expected beside {Path(path).name})")
    try:
        document = json.loads(json_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"checkpoint config {json_path} is not valid JSON: {error}") from None
    if not isinstance(document, dict) or "model" not in document or "config" not in document:
        raise ValueError(f"checkpoint config {json_path} lacks the 'model' and 'config' fields")
    return document


def load_checkpoint(path: Path | str, device: str | torch.device = "cpu") -> tuple[nn.Module, dict]:
    """Rebuild the network from the JSON alone, load the weights, eval mode. Returns (model, document)."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} not found")
    document = read_config(path)
    try:
        model = _build(document["model"], document["config"])
    except TypeError as error:
        raise ValueError(f"checkpoint config {config_path(path)} is invalid: {error}") from None
    try:
        state = load_file(str(path), device="cpu")
    except (SafetensorError, OSError, ValueError, RuntimeError) as error:
        raise ValueError(f"checkpoint {path} is corrupt or not a safetensors file: {error}") from None
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as error:
        first = str(error).splitlines()[0]
        raise ValueError(f"checkpoint {path} does not match its config {config_path(path).name}: {first}") from None
    return model.to(device).eval(), document
