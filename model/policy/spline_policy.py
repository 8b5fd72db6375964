"""`SplinePolicy`: a loaded spline-state policy (config + network + metadata), and `combine_policies`.

Behaviour cloning on the compact SplineFormer state (docs/design.md): the state is built by
model/policy/state.py from the features of model/policy/features.py, read by the network of
model/policy/network.py. Checkpoints are `NAME.safetensors` + `NAME.json` (model/checkpoint.py, kind
`splineformer-policy`).
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

from model.checkpoint import SPLINE_POLICY, load_checkpoint, save_checkpoint
from model.policy.config import PolicyConfig
from model.policy.stall_recovery import StallRecovery


@dataclass
class SplinePolicy:
    """A loaded policy: config + network (eval mode) + metadata."""

    config: PolicyConfig
    network: object  # model/policy/network.py: PolicyNet or EnsembleNet
    meta: dict

    def save(self, path: Path) -> Path:
        """Writes `path` (.safetensors) and its JSON; returns the weights path."""
        return save_checkpoint(path, self.network, self.meta)

    @staticmethod
    def load(path: Path) -> SplinePolicy:
        network, document = load_checkpoint(path, kind=SPLINE_POLICY)
        return SplinePolicy(network.config, network, document["meta"])

    def stall_recovery(self):
        """The pull-back rule this policy runs with (model/policy/stall_recovery.py; off when its config says 0)."""
        return StallRecovery(stall_steps=int(self.config.stall_recovery_steps),
                             no_progress_steps=int(self.config.stall_no_progress_steps),
                             reapproach=bool(self.config.stall_reapproach))

    def act(self, compact: np.ndarray, pooled: np.ndarray) -> np.ndarray:
        """(2,) action in [-1, 1] for one state, compact (C,) and pooled (P,) (the network alone, without the
        stall recovery)."""
        import torch

        with torch.no_grad():
            c = torch.as_tensor(compact, dtype=torch.float32).reshape(1, -1)
            p = torch.as_tensor(pooled, dtype=torch.float32).reshape(1, -1) if self.config.pooled_dim else None
            return self.network.actions(c, p)[0].numpy().astype(np.float64)


def combine_policies(members: list[SplinePolicy], note: str = "") -> SplinePolicy:
    """One ensemble policy from policies trained apart on the same state (every config field equal but
    `PolicyConfig.RUN_FIELDS`: dropout only acts in training, and the stall recovery is the first member's).
    Members that are ensembles themselves are flattened."""
    from model.policy.network import build_network  # torch

    nets, metas = [], []
    for policy in members:
        if policy.config.ensemble > 1:
            nets.extend(policy.network.members)
            metas.extend(policy.meta.get("members", [policy.meta] * policy.config.ensemble))
        else:
            nets.append(policy.network)
            metas.append(policy.meta)
    if len(nets) < 2:
        raise ValueError("an ensemble needs at least two member policies")
    first = replace(members[0].config, ensemble=1)
    for i, policy in enumerate(members[1:], start=1):
        other = replace(policy.config, ensemble=1, **{name: getattr(first, name) for name in PolicyConfig.RUN_FIELDS})
        if other != first:
            differ = [f.name for f in fields(PolicyConfig) if getattr(other, f.name) != getattr(first, f.name)]
            raise ValueError(f"member {i} reads a different state than member 0 (config fields {differ})")
    shape_models = {m.get("shape_checkpoint_id") for m in metas}
    if len(shape_models) > 1:
        raise ValueError(f"members were trained on different shape models {sorted(map(str, shape_models))}")
    config = replace(first, ensemble=len(nets))
    network = build_network(config)
    for member, net in zip(network.members, nets, strict=True):
        member.load_state_dict(net.state_dict())
    network.eval()
    keep = ("data", "episodes", "steps", "train_seed", "epochs", "shape_checkpoint_id", "note")
    meta = {
        "kind": "splineformer", "note": note,
        "members": [{k: ([Path(d).name for d in m[k]] if k == "data" else m[k]) for k in keep if k in m}
                    for m in metas],
        "shape_checkpoint_id": metas[0].get("shape_checkpoint_id"),
        "state": metas[0].get("state", "predicted"),
        "episodes": max(int(m.get("episodes", 0)) for m in metas),
    }
    return SplinePolicy(config, network, meta)
