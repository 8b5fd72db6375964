"""The guidewire inside a compiled MuJoCo scene (hardware/sim/scene.py), for hardware/sim/env.py.

Where the wire's bodies, joints and actuators are, the joint positions that make it straight, and the
contact forces on it: MuJoCo reports each contact once per geom pair; a contact counts for the wire when one
of its geoms belongs to a wire body, and for the tip when that body lies within the distal `tip_length_mm`.
"""

from __future__ import annotations

import math

import numpy as np

from hardware.sim.scene import SceneInfo


class WireModel:
    """Indices of the wire in one compiled `model`, and the contact forces on it."""

    def __init__(self, model, scene: SceneInfo, tip_length_mm: float):
        import mujoco  # heavy import kept local

        self._mj = mujoco
        self._model = model
        m = model
        self.body_ids = np.array([m.body(n).id for n in scene.wire_bodies])  # (S,) proximal first
        self.tip_site = m.site("tip").id
        self.push_q = m.jnt_qposadr[m.joint("push").id]
        self.twist_q = m.jnt_qposadr[m.joint("twist").id]
        self.push_act = m.actuator("push").id
        self.twist_act = m.actuator("twist").id
        seg = scene.segment_lengths_mm
        # Arc length from the tip to each body origin (proximal end of each segment), tip first.
        self.arc_from_tip_mm = np.concatenate([[0.0], np.cumsum(seg[::-1])])  # (S+1,)
        wire_geoms = np.array([g for g in range(m.ngeom) if m.geom_bodyid[g] in set(self.body_ids.tolist())])
        self._wire_geom_min = int(wire_geoms.min())
        self._wire_geom_end = int(wire_geoms.max()) + 1
        dist_from_tip_start = np.cumsum(seg[::-1])[::-1] - seg  # distal end of each segment, proximal->distal
        body_to_tipflag = {int(b): bool(dist_from_tip_start[i] < tip_length_mm)
                           for i, b in enumerate(self.body_ids)}
        self._geom_is_tip = np.array([body_to_tipflag[int(m.geom_bodyid[g])]
                                      for g in range(self._wire_geom_min, self._wire_geom_end)])
        self._force_buf = np.zeros(6)
        # Ball-joint positions that undo each body's rest rotation (a straight wire): (qpos address, (4,) quat).
        self.straight_qpos: list[tuple[int, np.ndarray]] = []
        for b in self.body_ids[1:]:
            jnt = m.body_jntadr[b]
            q = m.body_quat[b].copy()
            if abs(q[0]) < 1.0 - 1e-12:
                conj = np.array([q[0], -q[1], -q[2], -q[3]])
                self.straight_qpos.append((int(m.jnt_qposadr[jnt]), conj))

    def contact_forces(self, data) -> tuple[float, float]:
        """(tip force, whole-wire force) in N: sums of contact force magnitudes (mj_contactForce) over the
        wire's geoms in the distal `tip_length_mm`, and over all wire geoms."""
        d = data
        ncon = d.ncon
        if ncon == 0:
            return 0.0, 0.0
        tip_total = 0.0
        wire_total = 0.0
        buf = self._force_buf
        for i in range(ncon):
            con = d.contact[i]
            g1, g2 = con.geom[0], con.geom[1]
            is1 = self._wire_geom_min <= g1 < self._wire_geom_end
            is2 = self._wire_geom_min <= g2 < self._wire_geom_end
            if not (is1 or is2):
                continue
            self._mj.mj_contactForce(self._model, d, i, buf)
            magnitude = math.sqrt(buf[0] * buf[0] + buf[1] * buf[1] + buf[2] * buf[2])
            wire_total += magnitude
            g = g1 if is1 else g2
            if self._geom_is_tip[g - self._wire_geom_min]:
                tip_total += magnitude
        return tip_total, wire_total
