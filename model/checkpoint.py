"""The one checkpoint format of every model: weights in safetensors, a versioned JSON document beside them.

`NAME.safetensors` + `NAME.json`, the JSON being
`{"format_version": 2, "model": KIND, "config": {...every field...}, "meta": {...}}` with KIND one of `KINDS`.
The JSON alone rebuilds the network, without the code's defaults; policies keep their input normalisation in
the weights. Both files are written to temporaries first, then renamed.

Older files still load: format_version 1 (shape models only, the same layout) and the unversioned policy JSON
`{"kind": KIND, "config", "meta"}`. `read_config` returns every version in the current layout.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # torch is imported only when a network is built or saved
    import torch
    from torch import nn

FORMAT_VERSION = 2  # 1: shape models only; 2: every kind
SPLINEFORMER = "splineformer"
UNET = "unet"
SPLINE_POLICY = "splineformer-policy"
IMAGE_BC_POLICY = "image-bc-policy"
KINDS = (SPLINEFORMER, UNET, SPLINE_POLICY, IMAGE_BC_POLICY)
_KIND_OF_CLASS = {  # network class name -> kind it is saved as
    "SplineFormer": SPLINEFORMER, "UNet": UNET,
    "PolicyNet": SPLINE_POLICY, "EnsembleNet": SPLINE_POLICY, "ImageBCNet": IMAGE_BC_POLICY,
}


@dataclass(frozen=True)
class ModelKind:
    """How one kind's config goes to and from JSON, and how the network is built from the config."""

    config_from_dict: Callable[[dict], Any]
    config_to_dict: Callable[[Any], dict]
    build: Callable[[Any], nn.Module]


def model_kind_spec(kind: str) -> ModelKind:
    """The ModelKind of a kind name; its modules are imported here, on first use."""
    if kind == SPLINEFORMER:
        from model.shape.network import SplineFormer, SplineFormerConfig

        return ModelKind(SplineFormerConfig.from_dict, SplineFormerConfig.to_dict, SplineFormer)
    if kind == UNET:
        from model.shape.unet import UNet, UNetConfig

        return ModelKind(UNetConfig.from_dict, UNetConfig.to_dict, UNet)
    if kind == SPLINE_POLICY:
        from model.policy.config import PolicyConfig
        from model.policy.network import build_network

        return ModelKind(PolicyConfig.from_json, PolicyConfig.to_json, build_network)
    if kind == IMAGE_BC_POLICY:
        from model.policy.image_bc import ImageBCConfig, build_network

        return ModelKind(ImageBCConfig.from_json, ImageBCConfig.to_json, build_network)
    raise ValueError(f"unknown model kind {kind!r} (expected one of {', '.join(KINDS)})")


def model_kind(model: nn.Module) -> str:
    """The kind a network is saved as."""
    name = type(model).__name__
    if name not in _KIND_OF_CLASS:
        raise ValueError(f"cannot checkpoint a {name}")
    return _KIND_OF_CLASS[name]


def checkpoint_paths(path: Path | str) -> tuple[Path, Path]:
    """`run/m`, `run/m.safetensors` or `run/m.json` -> (weights, config) paths."""
    path = Path(path)
    stem = path.with_suffix("") if path.suffix in (".safetensors", ".json") else path
    return stem.with_name(stem.name + ".safetensors"), stem.with_name(stem.name + ".json")


def config_path(weights_path: Path | str) -> Path:
    return checkpoint_paths(weights_path)[1]


def _json_default(value):
    """numpy scalars and arrays and paths in `meta` (training summaries) as plain JSON."""
    import numpy as np

    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot write {type(value).__name__} to JSON")


def _config_text(document: dict) -> str:
    return json.dumps(document, indent=2, default=_json_default) + "\n"


def save_checkpoint(path: Path | str, model: nn.Module, meta: dict | None = None) -> Path:
    """Write the weights and their JSON (`path` in any form `checkpoint_paths` takes); returns the weights path."""
    from safetensors.torch import save_file

    weights, json_path = checkpoint_paths(path)
    weights.parent.mkdir(parents=True, exist_ok=True)
    model = getattr(model, "module", model)  # unwrap DDP
    kind = model_kind(model)
    state = {name: tensor.detach().to("cpu").contiguous() for name, tensor in model.state_dict().items()}
    document = {
        "format_version": FORMAT_VERSION,
        "model": kind,
        "config": model_kind_spec(kind).config_to_dict(model.config),
        "meta": meta or {},
    }
    tmp_weights = weights.with_name(weights.name + ".tmp")
    tmp_json = json_path.with_name(json_path.name + ".tmp")
    save_file(state, str(tmp_weights), metadata={"model": kind})
    tmp_json.write_text(_config_text(document))
    tmp_weights.chmod(0o644)  # readable like any other repository file
    tmp_weights.replace(weights)
    tmp_json.replace(json_path)
    return weights


def _current_layout(document: dict, json_path: Path) -> tuple[dict, str]:
    """Any readable version -> (`{"format_version": FORMAT_VERSION, "model", "config", "meta"}`, the name of the
    field the kind was read from: "model", or "kind" in the unversioned policy layout)."""
    version = document.get("format_version")
    kind_field = "model"
    if "format_version" not in document:
        if "kind" in document and "model" not in document:
            kind_field = "kind"  # the unversioned policy layout
    elif isinstance(version, bool) or version not in range(1, FORMAT_VERSION + 1):
        raise ValueError(f"checkpoint config {json_path}: field 'format_version' is {version!r}; this splineformer "
                         f"reads versions 1 to {FORMAT_VERSION} (a newer one wrote the file?)")
    missing = [name for name in (kind_field, "config") if name not in document]
    if missing:
        raise ValueError(f"checkpoint config {json_path} lacks the field(s) {missing}")
    kind = document[kind_field]
    if kind not in KINDS:
        raise ValueError(f"checkpoint config {json_path}: field {kind_field!r} is {kind!r}, not a known checkpoint "
                         f"kind ({', '.join(KINDS)})")
    for name in ("config", "meta"):
        if not isinstance(document.get(name, {}), dict):
            raise ValueError(f"checkpoint config {json_path}: field {name!r} is not a JSON object")
    current = {"format_version": FORMAT_VERSION, "model": kind, "config": dict(document["config"]),
               "meta": dict(document.get("meta") or {})}
    return current, kind_field


def read_config(path: Path | str, kind: str | None = None) -> dict:
    """The JSON document beside a checkpoint, in the current layout; with `kind`, one of that kind only."""
    weights, json_path = checkpoint_paths(path)
    if not json_path.is_file():
        raise FileNotFoundError(f"checkpoint config not found: {json_path} not found beside {weights.name}")
    try:
        document = json.loads(json_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"checkpoint config {json_path} is not valid JSON: {error}") from None
    if not isinstance(document, dict):
        raise ValueError(f"checkpoint config {json_path} is not a JSON object")
    document, kind_field = _current_layout(document, json_path)
    if kind is not None and document["model"] != kind:
        raise ValueError(f"checkpoint config {json_path}: field {kind_field!r} says checkpoint kind "
                         f"{document['model']!r}, expected {kind!r}")
    return document


def upgrade_config(path: Path | str) -> Path:
    """Rewrite an older JSON beside a checkpoint in the current format; the weights are not touched."""
    json_path = config_path(path)
    document = read_config(path)
    tmp_json = json_path.with_name(json_path.name + ".tmp")
    tmp_json.write_text(_config_text(document))
    tmp_json.replace(json_path)
    return json_path


def _check_tensors(state: dict, own: dict, weights: Path, json_name: str) -> None:
    """Clear errors for weights that were not written by the network the config describes."""
    missing, unexpected = sorted(set(own) - set(state)), sorted(set(state) - set(own))
    if missing or unexpected:
        raise ValueError(f"checkpoint {weights} does not match its config {json_name}: missing tensors "
                         f"{missing[:3]}, unexpected {unexpected[:3]}")
    for key, tensor in state.items():
        if tuple(tensor.shape) != tuple(own[key].shape):
            raise ValueError(f"checkpoint {weights} does not match its config {json_name}: tensor {key} has shape "
                             f"{tuple(tensor.shape)}, the config needs {tuple(own[key].shape)}")


def load_checkpoint(path: Path | str, device: str | torch.device = "cpu",
                    kind: str | None = None) -> tuple[nn.Module, dict]:
    """Rebuild the network from the JSON alone, load the weights, eval mode. Returns (model, document).

    With `kind` a checkpoint of another kind is refused."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    weights, json_path = checkpoint_paths(path)
    document = read_config(path, kind)
    if not weights.is_file():
        raise FileNotFoundError(f"checkpoint weights {weights} not found")
    spec = model_kind_spec(document["model"])
    try:
        model = spec.build(spec.config_from_dict(document["config"]))
    except (TypeError, ValueError) as error:
        raise ValueError(f"checkpoint config {json_path} is invalid: {error}") from None
    try:
        state = load_file(str(weights), device="cpu")
    except (SafetensorError, OSError, ValueError, RuntimeError) as error:
        raise ValueError(f"checkpoint {weights} is corrupt or not a safetensors file: {error}") from None
    _check_tensors(state, model.state_dict(), weights, json_path.name)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as error:
        first = str(error).splitlines()[0]
        raise ValueError(f"checkpoint {weights} does not match its config {json_path.name}: {first}") from None
    return model.to(device).eval(), document


def file_digest(path: Path | str, length: int = 12) -> str:
    """Short sha256 of a file's bytes: names the shape model a policy was trained on and keys prediction caches."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:length]
