"""The feet's closed-form terrain contacts (sim/quadruped/foot_contacts.py) against MuJoCo's own: MuJoCo C's
height-field collision of a free sphere on the same field at random places of every terrain type, and MuJoCo
Warp's contacts of the env's feet after some steps."""

import numpy as np
import pytest
import torch
import warp as wp

from sim.quadruped import foot_contacts as F
from sim.quadruped.heightscan import HeightScanner
from sim.quadruped.terrain import TERRAIN_TYPES, TerrainConfig, generate_terrain

RADIUS = 0.03  # ANYmal C's foot sphere [m]


def mujoco_sphere_on(terrain):
    """A MuJoCo C model of ``terrain`` as Newton hands a height field to MuJoCo (rows along y, elevations
    normalised to [0, 1] over the field's span, the geom at the span's bottom) and one free sphere of
    ``RADIUS``."""
    import mujoco

    h = terrain.heights
    nx, ny = h.shape
    s = terrain.cfg.horizontal_scale
    hx, hy = (nx - 1) * s / 2, (ny - 1) * s / 2
    lo, hi = float(h.min()), float(h.max())
    span = max(hi - lo, 1e-3)
    xml = f"""<mujoco><asset><hfield name="t" nrow="{ny}" ncol="{nx}"
        size="{hx} {hy} {span} {terrain.cfg.ground_depth}"/></asset>
      <worldbody><geom type="hfield" hfield="t" pos="{hx} {hy} {lo}"/>
        <body><freejoint/><geom type="sphere" size="{RADIUS}"/></body></worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    model.hfield_data[:] = ((h.T - lo) / span).ravel()
    return model


def mujoco_contact(model, data, center):
    """MuJoCo C's deepest contact of the sphere at ``center``: (dist, normal, pos), or None."""
    import mujoco

    data.qpos[:3] = center
    data.qpos[3:7] = (1.0, 0.0, 0.0, 0.0)
    mujoco.mj_forward(model, data)
    if data.ncon == 0:
        return None
    c = min((data.contact[i] for i in range(data.ncon)), key=lambda c: c.dist)
    return c.dist, np.array(c.frame[:3]), np.array(c.pos)


def ours(field, centers):
    """``sphere_contacts_kernel``'s (dist, normal, pos) of spheres of ``RADIUS`` at ``centers`` (M, 3); pos as
    MuJoCo places it, midway between the two surfaces."""
    m = len(centers)
    out = [wp.zeros(m, dtype=float), wp.zeros(m, dtype=wp.vec3), wp.zeros(m, dtype=wp.vec3)]
    wp.launch(F.sphere_contacts_kernel, m, [field, wp.array(centers, dtype=wp.vec3), RADIUS, *out])
    dist, point, normal = (o.numpy() for o in out)
    pos = 0.5 * (point + centers - normal * RADIUS)
    return dist, normal, pos


@pytest.mark.parametrize("kind", TERRAIN_TYPES)
def test_a_sphere_touches_every_terrain_type_as_mujoco_c_says(kind):
    """Spheres at 300 random places of a tile of ``kind`` (its harder row: stair edges and obstacle sides
    included), from 5 cm above the ground to 2.5 cm into it (centres above the surface: MuJoCo collides each cell's
    prism alone, so a sphere deeper than its radius escapes sideways there): where MuJoCo C finds a contact we find
    it too, at the same depth (0.1 mm), normal (0.01) and place (0.5 mm), and we find none where it finds none."""
    import mujoco

    terrain = generate_terrain(TerrainConfig(num_rows=2, types=(kind,), border_size=1.0))
    field = HeightScanner(terrain, "cpu").field
    model = mujoco_sphere_on(terrain)
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    x0, y0 = terrain.tile_center(1, 0)[:2]  # the harder row's tile
    xy = np.stack([x0, y0]) + rng.uniform(-3.9, 3.9, size=(300, 2))
    ground = np.array([_height_below(terrain, p) for p in xy])
    centers = np.column_stack([xy, ground + rng.uniform(RADIUS - 0.025, RADIUS + 0.05, size=300)])
    centers = centers.astype(np.float32)
    dist, normal, pos = ours(field, centers)
    touching = 0
    for k, c in enumerate(centers):
        theirs = mujoco_contact(model, data, c.astype(np.float64))
        if theirs is None:
            assert dist[k] > -1e-5, (k, c, dist[k])
            continue
        touching += 1
        assert dist[k] == pytest.approx(theirs[0], abs=1e-4), (k, c)
        assert np.linalg.norm(normal[k] - theirs[1]) < 1e-2, (k, c, normal[k], theirs[1])
        assert np.linalg.norm(pos[k] - theirs[2]) < 5e-4, (k, c)
    assert touching >= 25  # the comparison saw contacts, not only misses (32-98 of 300 per type)


def _height_below(terrain, xy):
    """The highest grid height within one sphere radius of ``xy``: a centre placed relative to it meets the
    ground near stair edges too."""
    s = terrain.cfg.horizontal_scale
    i0, i1 = int(np.floor((xy[0] - RADIUS) / s)), int(np.floor((xy[0] + RADIUS) / s)) + 1
    j0, j1 = int(np.floor((xy[1] - RADIUS) / s)), int(np.floor((xy[1] + RADIUS) / s)) + 1
    return float(terrain.heights[i0 : i1 + 1, j0 : j1 + 1].max())


def test_a_sphere_deep_in_the_ground_is_pushed_out_along_the_face():
    """A centre below a flat field's surface: the contact's depth is the centre's depth plus the radius, along
    +z (MuJoCo's prism-by-prism answer would push it out sideways through the nearest cell wall)."""
    cfg = TerrainConfig(num_rows=1, types=("flat",), border_size=1.0)
    terrain = generate_terrain(cfg)
    field = HeightScanner(terrain, "cpu").field
    z = float(terrain.heights[10, 10])
    centers = np.array([[1.03, 1.07, z - 0.01], [1.03, 1.07, z + 0.2]], np.float32)
    dist, normal, pos = ours(field, centers)
    assert dist[0] == pytest.approx(-0.01 - RADIUS, abs=1e-6)
    assert normal[0] == pytest.approx([0.0, 0.0, 1.0], abs=1e-6)
    assert pos[0] == pytest.approx(
        [1.03, 1.07, z - 0.02], abs=1e-6
    )  # midway: the surface and the sphere's bottom
    assert dist[1] == pytest.approx(0.2 - RADIUS, abs=1e-6)


def test_the_env_feet_touch_where_mujoco_warp_found_their_contacts():
    """The env's own run of MuJoCo Warp (its default contacts): after 30 steps of random actions on four terrain
    types, every foot that MuJoCo Warp found touching the field has our contact at the positions it collided
    (its geom_xpos), at its deepest contact's depth, normal and place, and no other foot penetrates."""
    from sim.quadruped.env import QuadrupedEnv, QuadrupedEnvConfig

    types = ("flat", "stairs_up", "rough_slope", "discrete")
    cfg = QuadrupedEnvConfig(terrain=TerrainConfig(num_rows=2, types=types, border_size=2.0), spawn="tiles")
    env = QuadrupedEnv(cfg, 8, "cpu", seed=0)
    g = torch.Generator().manual_seed(0)
    for _ in range(30):
        env.step(torch.randn(8, 12, generator=g) * 0.5)
    m, d = env.solver.mjw_model, env.solver.mjw_data
    n = int(d.nacon.numpy()[0])
    geom, world = d.contact.geom.numpy()[:n], d.contact.worldid.numpy()[:n]
    dist, pos, frame = d.contact.dist.numpy()[:n], d.contact.pos.numpy()[:n], d.contact.frame.numpy()[:n]
    sphere = int(__import__("mujoco").mjtGeom.mjGEOM_SPHERE)
    feet = np.flatnonzero(m.geom_type.numpy() == sphere)
    assert len(feet) == 4 and set(geom[:, 1].tolist()) <= set(feet.tolist())
    xpos = d.geom_xpos.numpy()
    centers = xpos[:, feet].reshape(-1, 3).astype(np.float32)
    od, on, op = ours(env.scanner.field, centers)
    pairs = 0
    for k in range(len(centers)):
        w, foot = divmod(k, 4)
        sel = np.flatnonzero((world == w) & (geom[:, 1] == feet[foot]))
        if len(sel) == 0:
            assert od[k] > -1e-5
            continue
        pairs += 1
        j = sel[np.argmin(dist[sel])]
        assert od[k] == pytest.approx(dist[j], abs=1e-5)
        assert np.linalg.norm(on[k] - frame[j][0]) < 1e-3
        assert np.linalg.norm(op[k] - pos[j]) < 1e-4
    assert pairs >= 16


@pytest.mark.parametrize("mode", ["analytic", "feet_only"])
def test_with_closed_form_feet_a_robot_stands_as_with_mujoco_feet_and_one_on_its_back_falls(mode):
    """The env with ``foot_contacts`` analytic or feet_only: the upright robot stands on its feet, carrying its
    weight, at the base height MuJoCo's own foot contacts give (within 2 mm over the last 20 steps); the one on
    its back touches the ground with its base (analytic: the pipeline's contacts; feet_only: its probe points
    below the surface) and its episode ends on that fall."""
    from sim.quadruped import kernels as K
    from tests.quadruped_drops import drop_upright_and_on_its_back, still_env

    env = still_env(foot_contacts=mode)
    analytic, fell = drop_upright_and_on_its_back(env)
    assert (env.pipeline is not None) == (mode == "analytic") and fell
    weight = env.model.body_mass.numpy().reshape(2, -1)[0].sum() * 9.81
    assert float(env.contact_forces[0, K.C_FOOT :].sum()) == pytest.approx(weight, rel=0.3)
    mujoco_feet, fell_mujoco = drop_upright_and_on_its_back(still_env())
    assert fell_mujoco
    assert np.abs(analytic[20:] - mujoco_feet[20:]).max() < 2e-3
    assert 0.4 < analytic[-1] < 0.65  # standing, not sunk or kneeling


def test_foot_contacts_is_checked_before_the_env_is_built():
    from sim.quadruped.env import QuadrupedEnvConfig

    with pytest.raises(ValueError, match="foot_contacts must be one of"):
        QuadrupedEnvConfig(foot_contacts="nearest").validate()


@wp.kernel
def _heights_kernel(hf: F.HeightField, xy: wp.array(dtype=wp.vec2), out: wp.array(dtype=float)):
    k = wp.tid()
    out[k] = F.field_height(hf, xy[k][0], xy[k][1])


def test_the_field_height_lies_on_the_triangles_the_contacts_use():
    """``field_height`` at 200 random points of a rough tile: the height of the plane through the three grid
    points of the triangle (cut from (i, j) to (i + 1, j + 1)) the point lies over, computed here in numpy."""
    terrain = generate_terrain(TerrainConfig(num_rows=2, types=("rough_slope",), border_size=1.0))
    field = HeightScanner(terrain, "cpu").field
    s, h = terrain.cfg.horizontal_scale, terrain.heights.astype(np.float64)
    xy = np.random.default_rng(1).uniform(1.0, 9.0, size=(200, 2)).astype(np.float32)
    out = wp.zeros(200, dtype=float)
    wp.launch(_heights_kernel, 200, [field, wp.array(xy, dtype=wp.vec2), out])
    u, v = xy[:, 0].astype(np.float64) / s, xy[:, 1].astype(np.float64) / s
    i, j = np.floor(u).astype(int), np.floor(v).astype(int)
    fu, fv = u - i, v - j
    lower = fu >= fv  # the triangle (i, j), (i + 1, j), (i + 1, j + 1)
    ref = np.where(
        lower,
        h[i, j] + fu * (h[i + 1, j] - h[i, j]) + fv * (h[i + 1, j + 1] - h[i + 1, j]),
        h[i, j] + fv * (h[i, j + 1] - h[i, j]) + fu * (h[i + 1, j + 1] - h[i, j + 1]),
    )
    assert np.abs(out.numpy() - ref).max() < 1e-5
    assert np.ptp(ref) > 0.05  # a rough field, not a flat one
