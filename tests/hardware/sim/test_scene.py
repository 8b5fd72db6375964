
import mujoco
import numpy as np
import pytest

from hardware.sim.anatomy.lumen import lumen_clearance, project_points
from hardware.sim.anatomy.phantom import generate_phantom
from hardware.sim.scene import SceneConfig, WireConfig, _ei_at, build_scene, wall_boxes


@pytest.fixture(scope="module")
def tree():
    return generate_phantom(2)


@pytest.fixture(scope="module")
def scene(tree):
    info = build_scene(tree)
    model = mujoco.MjModel.from_xml_string(info.xml)
    return info, model


def test_model_settings(scene):
    info, model = scene
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_DISCRETE
    assert model.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    assert model.opt.timestep == pytest.approx(0.002)
    assert np.allclose(model.opt.gravity, 0.0)
    assert 1500 < info.wall_geoms < 4000
    push = model.actuator("push")
    assert np.allclose(model.actuator_forcerange[push.id], [-1.0, 1.0])  # push force limited to 1 N
    wire_geom = model.geom(model.body(info.wire_bodies[-1]).geomadr[0])
    assert wire_geom.size[0] == pytest.approx(0.89e-3 / 2)
    assert np.allclose(model.geom_solref[wire_geom.id], [0.002, 1.0])
    assert np.allclose(model.geom_solimp[wire_geom.id][:3], [0.99, 0.999, 0.0005])


def test_wire_segments_and_stiffness_taper(scene):
    info, model = scene
    seg = info.segment_lengths_mm
    assert seg.sum() == pytest.approx(280.0)
    assert np.allclose(seg[-20:], 2.0)  # distal 40 mm in 2 mm segments
    assert np.all(seg[:-20] <= 8.0 + 1e-9)
    stiffness = np.array([model.jnt_stiffness[model.body_jntadr[model.body(n).id]] for n in info.wire_bodies[1:]])
    span_m = 0.5 * (seg[:-1] + seg[1:]) * 1e-3
    ei = stiffness * span_m  # joint stiffness = EI / l
    assert np.all(np.diff(ei) <= 1e-15)  # softer toward the tip
    assert ei[0] == pytest.approx(2e-4)
    wire = WireConfig()
    assert _ei_at(0.0, wire) == pytest.approx(5e-6)
    assert _ei_at(100.0, wire) == pytest.approx(2e-4)
    assert stiffness[-1] == pytest.approx(_ei_at(2.0, wire) / 2e-3, rel=1e-3)


def test_angled_tip_has_a_45_degree_rest_bend_straight_has_none(tree):
    for kind, expected in (("angled", 45.0), ("straight", 0.0)):
        info = build_scene(tree, SceneConfig(wire=WireConfig(kind=kind)))
        model = mujoco.MjModel.from_xml_string(info.xml)
        quats = np.array([model.body(n).quat for n in info.wire_bodies[1:]])
        angles = 2.0 * np.degrees(np.arccos(np.clip(np.abs(quats[:, 0]), 0.0, 1.0)))
        assert angles.sum() == pytest.approx(expected, abs=1e-6)
        bent = np.nonzero(angles > 1e-9)[0]
        if kind == "angled":
            dist_from_tip = np.cumsum(info.segment_lengths_mm[::-1])[::-1][1:]  # at each joint
            assert dist_from_tip[bent].min() >= 8.0 - 1e-6
            assert dist_from_tip[bent].max() <= 18.0 + 1e-6


def test_wall_panels_are_tangent_to_the_lumen(tree):
    boxes = wall_boxes(tree)
    full = [b for b in boxes if b[2][2] > 1.5 and b[2][1] < 1.6]  # unsplit panels (caps excluded)
    inner = np.array([c - rot[:, 1] * half[1] for c, rot, half in full])
    gap = np.full(len(inner), np.inf)
    for vessel in tree.vessels.values():
        proj = project_points(inner, vessel.centerline_mm, vessel.radius_mm)
        gap = np.minimum(gap, np.abs(proj.distance - proj.radius))
    assert np.median(gap) < 0.05
    assert np.percentile(gap, 90) < 0.3
    # Panels are proper rotations (right-handed), so MuJoCo places them where we think.
    for _, rot, _ in boxes[:200]:
        assert np.linalg.det(rot) == pytest.approx(1.0, abs=1e-6)


def test_walls_are_closed_except_at_vessel_ends(tree, scene):
    """Rays from inside the lumen hit a wall before leaving the lumen (junctions open into the other lumen)."""
    info, model = scene
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    rng = np.random.default_rng(0)
    geomid = np.zeros(1, np.int32)
    wall_group = np.array([1, 0, 0, 0, 0, 0], np.uint8)
    wire_body = model.body(info.wire_bodies[0]).id
    escapes = 0
    tested = 0
    for vessel in tree.vessels.values():
        n = len(vessel.centerline_mm)
        for _ in range(60):
            i = int(rng.integers(6, n - 6))  # away from the open access end and the capped ends
            origin = vessel.centerline_mm[i] + rng.normal(size=3) * vessel.radius_mm[i] * 0.2
            if lumen_clearance(tree, origin)[0] < 1.0:
                continue
            direction = rng.normal(size=3)
            direction /= np.linalg.norm(direction)
            dist = mujoco.mj_ray(model, data, origin * 1e-3, direction, wall_group, 1, wire_body, geomid)
            tested += 1
            if dist < 0:
                escapes += direction[2] > -0.9  # straight down the open descending aorta is fine
                continue
            hit = origin + direction * (dist * 1e3 + 0.01)
            if lumen_clearance(tree, hit)[0] < -0.6:
                # The hit point must be at the lumen surface, not beyond a gap.
                far = project_points(hit[None], vessel.centerline_mm, vessel.radius_mm)
                escapes += bool(far.arclength[0] > 8.0)
    assert tested > 150
    assert escapes == 0


def test_hinge_joint_variant_builds_with_rest_angles(tree):
    info = build_scene(tree, SceneConfig(wire=WireConfig(joints="hinge3", twist_ratio=2.0)))
    model = mujoco.MjModel.from_xml_string(info.xml)
    assert model.njnt == 2 + 3 * (len(info.wire_bodies) - 1)
    rest = np.degrees(model.qpos_spring[2:]).reshape(-1, 3)  # (bend x, bend y, twist) per link
    assert rest[:, 0].sum() == pytest.approx(45.0)
    with pytest.raises(ValueError, match="joints"):
        WireConfig(joints="spring")
