"""The feet's contacts with the terrain in closed form (issue 47): a foot is a sphere, the terrain a height field
triangulated as MuJoCo triangulates it, so each foot's contact is the nearest point of the few triangles under
it -- one thread per foot and a handful of point-triangle distances, where MuJoCo Warp runs GJK / EPA on every
prism under the foot.

``sphere_field_contact`` is that contact; ``foot_contacts_kernel`` writes one per foot into Newton's
``Contacts`` after whatever the collision pipeline wrote there, for ``SolverMuJoCo(use_mujoco_contacts=False)``
to turn into MuJoCo contacts (``QuadrupedEnvConfig.foot_contacts = "analytic"``). With ``"feet_only"`` nothing
else touches the terrain: ``body_terrain_kernel`` tells which body shapes reach into it, from points of their
surfaces, for the termination and the collision penalty. World frame, metres."""

from __future__ import annotations

import warp as wp

from sim.quadruped.heightscan import HeightField, field_cell


@wp.struct
class FieldContact:
    """A sphere's contact with the height field: ``dist`` [m] between the two surfaces along ``normal``
    (negative: penetration), ``normal`` the unit normal from the terrain towards the sphere, ``point`` the
    terrain's surface point nearest the sphere's centre."""

    dist: float
    point: wp.vec3
    normal: wp.vec3


@wp.func
def closest_on_triangle(p: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3) -> wp.vec3:
    """The point of triangle abc nearest ``p`` (Ericson, Real-Time Collision Detection, 5.1.5: the Voronoi
    region of a vertex, an edge or the face)."""
    ab = b - a
    ac = c - a
    ap = p - a
    d1 = wp.dot(ab, ap)
    d2 = wp.dot(ac, ap)
    if d1 <= 0.0 and d2 <= 0.0:
        return a
    bp = p - b
    d3 = wp.dot(ab, bp)
    d4 = wp.dot(ac, bp)
    if d3 >= 0.0 and d4 <= d3:
        return b
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        return a + ab * (d1 / (d1 - d3))
    cp = p - c
    d5 = wp.dot(ab, cp)
    d6 = wp.dot(ac, cp)
    if d6 >= 0.0 and d5 <= d6:
        return c
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        return a + ac * (d2 / (d2 - d6))
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        return b + (c - b) * ((d4 - d3) / ((d4 - d3) + (d5 - d6)))
    denom = 1.0 / (va + vb + vc)
    return a + ab * (vb * denom) + ac * (vc * denom)


@wp.func
def _vertex(hf: HeightField, i: int, j: int) -> wp.vec3:
    """Grid point (i, j) of the field in world coordinates."""
    return wp.vec3(float(i) * hf.spacing, float(j) * hf.spacing, hf.heights[i, j])


@wp.func
def _cross_xy(o: wp.vec3, p: wp.vec3, q: wp.vec3) -> float:
    """The z of (p - o) x (q - o): which side of the line o-p the point q lies on, seen from above."""
    return (p[0] - o[0]) * (q[1] - o[1]) - (p[1] - o[1]) * (q[0] - o[0])


@wp.func
def _over_triangle(x: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3) -> bool:
    """Whether x lies above or below triangle abc, i.e. inside its projection on the x-y plane."""
    d1 = _cross_xy(a, b, x)
    d2 = _cross_xy(b, c, x)
    d3 = _cross_xy(c, a, x)
    has_neg = d1 < 0.0 or d2 < 0.0 or d3 < 0.0
    has_pos = d1 > 0.0 or d2 > 0.0 or d3 > 0.0
    return not (has_neg and has_pos)


@wp.func
def _triangle_contact(
    center: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3, best: FieldContact
) -> FieldContact:
    """``best`` or the sphere centre's contact with triangle abc (taken as the top of the solid below it, as
    MuJoCo takes a height field's prisms), whichever is nearer: ``dist`` here is the centre's signed distance,
    negative inside the solid."""
    up = wp.normalize(wp.cross(b - a, c - a))
    if up[2] < 0.0:
        up = -up
    q = closest_on_triangle(center, a, b, c)
    diff = center - q
    gap = wp.length(diff)
    below = wp.dot(center - a, up)
    out = best
    if below < 0.0 and _over_triangle(center, a, b, c):
        d = below  # inside the solid under the face: pushed out along the face's normal
        if d < best.dist:
            out.dist = d
            out.point = center - up * below
            out.normal = up
    elif gap < best.dist:
        out.dist = gap
        out.point = q
        out.normal = up
        if gap > 1.0e-9:
            out.normal = diff / gap
    return out


@wp.func
def sphere_field_contact(hf: HeightField, center: wp.vec3, radius: float) -> FieldContact:
    """The contact of a sphere (``center`` [m], ``radius`` [m]) with the field: the nearest of the triangles
    of the cells within ``radius`` of the centre in x and y. Cell (i, j) is cut along its diagonal from grid
    point (i, j) to (i + 1, j + 1), as MuJoCo cuts a height field's cells (its rows run along y). ``dist`` is
    1e10 where no cell lies that near (the centre off the field)."""
    s = hf.spacing
    best = FieldContact()
    best.dist = 1.0e10
    best.point = center
    best.normal = wp.vec3(0.0, 0.0, 1.0)
    i_lo = wp.max(int(wp.floor((center[0] - radius) / s)), 0)
    i_hi = wp.min(int(wp.floor((center[0] + radius) / s)), hf.nx - 2)
    j_lo = wp.max(int(wp.floor((center[1] - radius) / s)), 0)
    j_hi = wp.min(int(wp.floor((center[1] + radius) / s)), hf.ny - 2)
    for i in range(i_lo, i_hi + 1):
        for j in range(j_lo, j_hi + 1):
            a = _vertex(hf, i, j)
            b = _vertex(hf, i, j + 1)
            c = _vertex(hf, i + 1, j)
            d = _vertex(hf, i + 1, j + 1)
            best = _triangle_contact(center, a, b, d, best)
            best = _triangle_contact(center, a, c, d, best)
    if best.dist < 1.0e9:
        best.dist = best.dist - radius
    return best


@wp.kernel
def sphere_contacts_kernel(
    hf: HeightField,
    centers: wp.array(dtype=wp.vec3),
    radius: float,
    dist: wp.array(dtype=float),
    point: wp.array(dtype=wp.vec3),
    normal: wp.array(dtype=wp.vec3),
):
    """``sphere_field_contact`` of each of M spheres of one radius at ``centers`` (M,): the test and probe
    path."""
    k = wp.tid()
    c = sphere_field_contact(hf, centers[k], radius)
    dist[k] = c.dist
    point[k] = c.point
    normal[k] = c.normal


@wp.kernel
def foot_contacts_kernel(
    hf: HeightField,
    body_q: wp.array(dtype=wp.transform),
    shape_body: wp.array(dtype=int),
    shape_transform: wp.array(dtype=wp.transform),
    shape_scale: wp.array(dtype=wp.vec3),
    shape_margin: wp.array(dtype=float),
    foot_shapes: wp.array(dtype=int),
    terrain_shape: int,
    contact_max: int,
    count: wp.array(dtype=wp.int32),
    shape0: wp.array(dtype=wp.int32),
    shape1: wp.array(dtype=wp.int32),
    point0: wp.array(dtype=wp.vec3),
    point1: wp.array(dtype=wp.vec3),
    offset0: wp.array(dtype=wp.vec3),
    offset1: wp.array(dtype=wp.vec3),
    margin0: wp.array(dtype=float),
    margin1: wp.array(dtype=float),
    normal: wp.array(dtype=wp.vec3),
):
    """One Newton contact per foot sphere (``foot_shapes``: (F,) global shape indices) with the terrain shape, in
    slot ``count[0] + foot`` (after the pipeline's contacts, so the order is fixed): shape 0 the terrain (no body:
    its point in world coordinates), shape 1 the foot (its centre in its body's frame, the surface offset one
    radius along -normal in that frame); a foot farther than its margin from the terrain gets shape0 = -1, which
    the solver's conversion skips. ``foot_contacts_count_kernel`` then moves ``count`` past the feet."""
    f = wp.tid()
    slot = count[0] + f
    if slot >= contact_max:
        return
    s = foot_shapes[f]
    b = shape_body[s]
    x_wb = body_q[b]
    center_local = wp.transform_get_translation(shape_transform[s])
    center = wp.transform_point(x_wb, center_local)
    radius = shape_scale[s][0]
    c = sphere_field_contact(hf, center, radius)
    reach = shape_margin[s] + shape_margin[terrain_shape]
    if c.dist >= reach:
        shape0[slot] = -1
        shape1[slot] = -1
        return
    shape0[slot] = terrain_shape
    shape1[slot] = s
    point0[slot] = c.point
    point1[slot] = center_local
    offset0[slot] = wp.vec3(0.0, 0.0, 0.0)
    thickness = radius + shape_margin[s]
    offset1[slot] = -wp.quat_rotate_inv(wp.transform_get_rotation(x_wb), c.normal) * thickness
    margin0[slot] = shape_margin[terrain_shape]
    margin1[slot] = thickness
    normal[slot] = c.normal


@wp.kernel
def foot_contacts_count_kernel(count: wp.array(dtype=wp.int32), num_feet: int, contact_max: int):
    """Move the contact count past the feet's slots (``foot_contacts_kernel``), within the buffer."""
    count[0] = wp.min(count[0] + num_feet, contact_max)


@wp.kernel
def foot_contacts_begin_kernel(count: wp.array(dtype=wp.int32), generation: wp.array(dtype=wp.int32)):
    """An empty contact buffer for a substep without the collision pipeline: no contacts yet, and a new
    generation, so the solver converts the buffer afresh (as the pipeline's own first launch does)."""
    count[0] = 0
    g = generation[0]
    if g == 2147483647:
        g = 0
    else:
        g = g + 1
    generation[0] = g


@wp.func
def field_height(hf: HeightField, x: float, y: float) -> float:
    """The field's height [m] at world (x, y) on its triangles (cut as ``sphere_field_contact`` cuts them: cell
    (i, j) along its diagonal from grid point (i, j) to (i + 1, j + 1)); off the field the nearest edge's."""
    i, j, fu, fv = field_cell(hf, x, y)
    h00 = hf.heights[i, j]
    h11 = hf.heights[i + 1, j + 1]
    if fu >= fv:
        return h00 + fu * (hf.heights[i + 1, j] - h00) + fv * (h11 - hf.heights[i + 1, j])
    return h00 + fv * (hf.heights[i, j + 1] - h00) + fu * (h11 - hf.heights[i, j + 1])


@wp.func
def _probe_point(kind: int, box: int, size: wp.vec3, a: int, b: int, c: int) -> wp.vec3:
    """Point (a, b, c) of a shape's 27 surface and centre probes in its own frame: a box's corners, edge middles,
    face centres and centre ({-1, 0, 1}^3 times its half extents); a cylinder's (radius, half height along z)
    three rings of nine points (a, b over the ring's angles) at z = -h, 0, h."""
    if kind == box:
        return wp.vec3(float(a) * size[0], float(b) * size[1], float(c) * size[2])
    angle = float((a + 1) * 3 + (b + 1)) * (2.0 * wp.pi / 9.0)
    return wp.vec3(size[0] * wp.cos(angle), size[0] * wp.sin(angle), float(c) * size[1])


GEOMETRIC_CONTACT_FORCE = wp.constant(1.0e3)
"""The force [N] a body shape reaching into the terrain puts in the contact table with ``feet_only``: beyond every
threshold of the termination and the collision penalty, which only ask whether a shape touches."""


@wp.kernel
def body_terrain_kernel(
    hf: HeightField,
    body_q: wp.array(dtype=wp.transform),
    shape_body: wp.array(dtype=int),
    shape_transform: wp.array(dtype=wp.transform),
    shape_scale: wp.array(dtype=wp.vec3),
    shape_type: wp.array(dtype=int),
    box_type: int,
    checked: wp.array2d(dtype=int),
    table: wp.array2d(dtype=wp.float32),
):
    """[env, slot] of the contact table (``checked``: each slot's global shape index, -1 for none): the body
    shapes with ``feet_only``, which no contact holds up, marked as touching (``GEOMETRIC_CONTACT_FORCE``) where
    one of their 27 probe points (``_probe_point``) lies below the field's surface."""
    env, slot = wp.tid()
    s = checked[env, slot]
    if s < 0:
        return
    x_ws = wp.transform_multiply(body_q[shape_body[s]], shape_transform[s])
    deepest = wp.float32(-1.0e10)
    for a in range(-1, 2):
        for b in range(-1, 2):
            for c in range(-1, 2):
                p = wp.transform_point(x_ws, _probe_point(shape_type[s], box_type, shape_scale[s], a, b, c))
                deepest = wp.max(deepest, field_height(hf, p[0], p[1]) - p[2])
    if deepest > 0.0:
        table[env, slot] = GEOMETRIC_CONTACT_FORCE
