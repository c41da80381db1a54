"""A ray-casting renderer for MJX models that runs inside jit on every JAX backend.

The pinned MJX renders only through MuJoCo Warp, so on a CPU there is no renderer to call.
This one casts one ray per pixel against every visible geom (plane, sphere, capsule,
ellipsoid, cylinder, box), keeps the nearest hit, and shades it the way MuJoCo's OpenGL
renderer does: the geom's or its material's colour (a 2-D texture on planes, e.g. DMC's
checker floor), the headlight and the model's lights (ambient, diffuse, specular, spot
cones), and the skybox texture where nothing is hit. It leaves out shadows, the floor's
reflection and haze; `docs/rendering.md` measures what that costs against `mujoco.Renderer`.

    spec = render.RenderSpec.of(mj_model, height=64, width=64, camera=0)
    frame = render.render(spec, mjx_model, mjx_data)   # rgb uint8 [H, W, 3], depth, geom

Everything that differs between a family's members (geom sizes, colours) is read from the
(batched) mjx.Model, so each member is drawn with its own geometry; the spec holds what is
static: which geoms are drawn, their types, the textures and the pixel grid.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

_PLANE, _SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX = (
    int(mujoco.mjtGeom.mjGEOM_PLANE), int(mujoco.mjtGeom.mjGEOM_SPHERE),
    int(mujoco.mjtGeom.mjGEOM_CAPSULE), int(mujoco.mjtGeom.mjGEOM_ELLIPSOID),
    int(mujoco.mjtGeom.mjGEOM_CYLINDER), int(mujoco.mjtGeom.mjGEOM_BOX))
DRAWN_TYPES = (_PLANE, _SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX)
# mujoco.Renderer draws geom groups 0, 1 and 2 by default (mjvOption.geomgroup).
VISIBLE_GROUPS = (0, 1, 2)
# Sky texels per cube face: MuJoCo's builtin gradient is smooth, so 64 texels keep it within
# one 8-bit step while the whole skybox is a 72 KiB constant instead of 11 MiB.
_SKY_TEXELS = 64


@struct.dataclass
class Frame:
    """rgb uint8 [H, W, 3]; depth float32 [H, W] (distance along the camera axis, as
    mujoco.Renderer's depth; 0 where nothing is hit); geom int32 [H, W] (-1: sky)."""

    rgb: jax.Array
    depth: jax.Array
    geom: jax.Array


@dataclasses.dataclass(frozen=True)
class RenderSpec:
    """What one camera of one model needs that does not change between members or steps."""

    height: int
    width: int
    camera: int
    geoms: np.ndarray        # drawn geom ids
    type_blocks: tuple       # (mjtGeom type, start, stop) into geoms, which are sorted by type
    plane_texture: np.ndarray | None  # float32 [T, T, 3] in [0, 1], the floor's 2-D texture
    plane_texture_geoms: np.ndarray   # bool per drawn geom: sampled from plane_texture
    plane_texrepeat: np.ndarray       # [2], texture repeats per metre (texuniform) or per plane
    plane_texuniform: bool
    sky: np.ndarray | None   # float32 [6, S, S, 3], cube faces +x, -x, +y, -y, +z, -z
    sky_rgb: np.ndarray      # float32 [3], where the model has no skybox (MuJoCo's black)
    sky_fixed: np.ndarray | None  # float32 [H, W, 3]: the sky behind each pixel of a camera
                                  # whose orientation never changes
    headlight: tuple         # (ambient, diffuse, specular) as float32 [3] each
    headlight_active: bool
    lights: tuple            # (id, mjtLightType, mjtCamLight mode, body, target body) per active light

    @classmethod
    def of(cls, mj_model: mujoco.MjModel, *, height: int, width: int, camera: int = 0) -> RenderSpec:
        if not (isinstance(height, int) and isinstance(width, int)) or height < 1 or width < 1:
            raise ValueError(f"image size must be positive integers, got {height}x{width}")
        if not 0 <= camera < mj_model.ncam:
            raise ValueError(f"camera {camera} does not exist: the model has {mj_model.ncam} "
                             f"camera(s), 0..{mj_model.ncam - 1}")
        rgba = np.where((mj_model.geom_matid >= 0)[:, None],
                        mj_model.mat_rgba[np.maximum(mj_model.geom_matid, 0)], mj_model.geom_rgba)
        visible = (np.isin(mj_model.geom_group, VISIBLE_GROUPS) & (rgba[:, 3] > 0)
                   & np.isin(mj_model.geom_type, DRAWN_TYPES))
        skipped = sorted({mujoco.mjtGeom(t).name for t in mj_model.geom_type[
            np.isin(mj_model.geom_group, VISIBLE_GROUPS) & (rgba[:, 3] > 0)
            & ~np.isin(mj_model.geom_type, DRAWN_TYPES)]})
        if skipped:
            raise ValueError(f"the renderer draws only {', '.join(mujoco.mjtGeom(t).name for t in DRAWN_TYPES)}; "
                             f"this model has visible {', '.join(skipped)} geoms")
        geoms = np.flatnonzero(visible)
        geoms = geoms[np.argsort(mj_model.geom_type[geoms], kind="stable")]
        types = mj_model.geom_type[geoms].astype(np.int32)
        blocks = tuple((int(k), int(np.flatnonzero(types == k)[0]), int(np.flatnonzero(types == k)[-1]) + 1)
                       for k in np.unique(types))
        texture, tex_geoms, texrepeat, uniform = _plane_texture(mj_model, geoms)
        head = mj_model.vis.headlight
        sky = _skybox(mj_model)
        return cls(height=height, width=width, camera=camera, geoms=geoms,
                   type_blocks=blocks, plane_texture=texture,
                   plane_texture_geoms=tex_geoms, plane_texrepeat=texrepeat, plane_texuniform=uniform,
                   sky=sky, sky_rgb=np.zeros(3, np.float32),
                   sky_fixed=_fixed_sky(mj_model, sky, camera, height, width),
                   headlight=tuple(np.asarray(v, np.float32) for v in (head.ambient, head.diffuse, head.specular)),
                   headlight_active=bool(head.active),
                   lights=tuple((i, int(mj_model.light_type[i]), int(mj_model.light_mode[i]),
                                 int(mj_model.light_bodyid[i]), int(mj_model.light_targetbodyid[i]))
                                for i in range(mj_model.nlight) if mj_model.light_active[i]))


def _texture_rgb(mj_model, tex: int) -> np.ndarray:
    h, w, c = mj_model.tex_height[tex], mj_model.tex_width[tex], mj_model.tex_nchannel[tex]
    adr = mj_model.tex_adr[tex]
    data = mj_model.tex_data[adr:adr + h * w * c].reshape(h, w, c)[..., :3]
    return data.astype(np.float32) / 255.0


def _plane_texture(mj_model, geoms):
    """The one 2-D texture drawn on planes (DMC's checker floor), if any."""
    rgb_role = int(mujoco.mjtTextureRole.mjTEXROLE_RGB)
    tex_of = lambda g: (mj_model.mat_texid[mj_model.geom_matid[g], rgb_role]
                        if mj_model.geom_matid[g] >= 0 else -1)
    textured = [g for g in geoms if mj_model.geom_type[g] == _PLANE and tex_of(g) >= 0
                and mj_model.tex_type[tex_of(g)] == int(mujoco.mjtTexture.mjTEXTURE_2D)]
    flags = np.isin(geoms, textured)
    if not textured:
        return None, flags, np.ones(2, np.float32), True
    if len(textured) > 1:
        raise ValueError("the renderer draws one textured plane per model (DMC's floor); this model has "
                         f"{len(textured)}")
    mat = int(mj_model.geom_matid[textured[0]])
    return (_texture_rgb(mj_model, int(tex_of(textured[0]))), flags,
            mj_model.mat_texrepeat[mat].astype(np.float32), bool(mj_model.mat_texuniform[mat]))


def _fixed_sky(mj_model, sky, camera, height, width):
    """The camera's sky image if the camera's orientation is constant: tracking cameras keep
    their initial orientation, and a fixed camera on a body welded to the world never turns."""
    modes = mujoco.mjtCamLight
    mode = int(mj_model.cam_mode[camera])
    welded = mj_model.body_weldid[mj_model.cam_bodyid[camera]] == 0
    if mode not in (int(modes.mjCAMLIGHT_TRACK), int(modes.mjCAMLIGHT_TRACKCOM)) and not (
            mode == int(modes.mjCAMLIGHT_FIXED) and welded):
        return None
    if sky is None:
        return np.zeros((height, width, 3), np.float32)
    data = mujoco.MjData(mj_model)
    mujoco.mj_forward(mj_model, data)
    rays = np.asarray(camera_rays(height, width, float(mj_model.cam_fovy[camera]))).reshape(-1, 3)
    rays = rays @ data.cam_xmat[camera].reshape(3, 3).T
    return np.asarray(_sample_sky(jnp.asarray(sky), jnp.asarray(rays))).reshape(height, width, 3)


def _skybox(mj_model) -> np.ndarray | None:
    sky = np.flatnonzero(mj_model.tex_type == int(mujoco.mjtTexture.mjTEXTURE_SKYBOX))
    if sky.size == 0:
        return None
    rgb = _texture_rgb(mj_model, int(sky[0]))
    side = rgb.shape[1]
    faces = rgb.reshape(6, side, side, 3)
    step = max(1, side // _SKY_TEXELS)
    # Box-filter down to _SKY_TEXELS per side (a gradient loses nothing).
    n = side // step
    return faces[:, :n * step, :n * step].reshape(6, n, step, n, step, 3).mean((2, 4)).astype(np.float32)


# -- rays against geoms, in each geom's local frame --------------------------------------------
# Vectors are (x, y, z) tuples of arrays, [G, 1] per geom or [G, P] per geom and pixel: XLA's
# CPU code runs elementwise work on separate component arrays ~30x faster than on [..., 3].

def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _quadratic_near(a, b, c):
    """Smallest root >= 0 of a t^2 + 2 b t + c = 0 (inf if none)."""
    det = b * b - a * c
    root = jnp.sqrt(jnp.maximum(det, 0.0))
    inv = 1.0 / jnp.where(jnp.abs(a) < 1e-12, 1e-12, a)
    t0, t1 = (-b - root) * inv, (-b + root) * inv
    t = jnp.where(t0 >= 0, t0, t1)
    return jnp.where((det >= 0) & (t >= 0), t, jnp.inf)


def _safe(x):
    return jnp.where(jnp.abs(x) < 1e-12, 1e-12, x)


def _hit_plane(size, p, v):
    t = -p[2] / _safe(v[2])
    inside = jnp.ones_like(t, bool)
    for axis in (0, 1):
        q = p[axis] + t * v[axis]
        inside &= (size[axis] <= 0) | (jnp.abs(q) <= size[axis])
    # Only the front face, as MuJoCo draws planes.
    return jnp.where((v[2] < 0) & (t >= 0) & inside, t, jnp.inf)


def _hit_sphere(size, p, v):
    return _quadratic_near(_dot(v, v), _dot(v, p), _dot(p, p) - size[0] ** 2)


def _hit_ellipsoid(size, p, v):
    s = tuple(1.0 / jnp.square(c) for c in size)
    sv = tuple(si * vi for si, vi in zip(s, v))
    return _quadratic_near(_dot(sv, v), _dot(sv, p), _dot(tuple(si * pi for si, pi in zip(s, p)), p) - 1.0)


def _hit_side(size, p, v):
    """The round side of a z-axis cylinder of radius size[0], |z| <= size[1]."""
    t = _quadratic_near(v[0] * v[0] + v[1] * v[1], v[0] * p[0] + v[1] * p[1],
                        p[0] * p[0] + p[1] * p[1] - size[0] ** 2)
    return jnp.where(jnp.abs(p[2] + t * v[2]) <= size[1], t, jnp.inf)


def _hit_capsule(size, p, v):
    t = _hit_side(size, p, v)
    for end in (1.0, -1.0):
        t = jnp.minimum(t, _hit_sphere(size, (p[0], p[1], p[2] - end * size[1]), v))
    return t


def _hit_cylinder(size, p, v):
    t = _hit_side(size, p, v)
    for end in (1.0, -1.0):
        tc = (end * size[1] - p[2]) / _safe(v[2])
        qx, qy = p[0] + tc * v[0], p[1] + tc * v[1]
        t = jnp.minimum(t, jnp.where((tc >= 0) & (qx * qx + qy * qy <= size[0] ** 2), tc, jnp.inf))
    return t


def _hit_box(size, p, v):
    near, far = -jnp.inf, jnp.inf
    for axis in range(3):
        inv = 1.0 / _safe(v[axis])
        t1, t2 = (-size[axis] - p[axis]) * inv, (size[axis] - p[axis]) * inv
        near, far = jnp.maximum(near, jnp.minimum(t1, t2)), jnp.minimum(far, jnp.maximum(t1, t2))
    # From outside only (a camera inside a box sees nothing of it, like back-face culling).
    return jnp.where((near <= far) & (near >= 0), near, jnp.inf)


_HIT = {_PLANE: _hit_plane, _SPHERE: _hit_sphere, _CAPSULE: _hit_capsule,
        _ELLIPSOID: _hit_ellipsoid, _CYLINDER: _hit_cylinder, _BOX: _hit_box}


def _normal(kind, size, q):
    """Outward (unnormalised) surface normal at local point q on geoms of type `kind`."""
    zero = jnp.zeros_like(q[0])
    if kind == _PLANE:
        return zero, zero, jnp.ones_like(q[0])
    if kind == _SPHERE:
        return q
    if kind == _CAPSULE:
        return q[0], q[1], q[2] - jnp.clip(q[2], -size[1], size[1])
    if kind == _ELLIPSOID:
        return tuple(qi / jnp.square(si) for qi, si in zip(q, size))
    if kind == _CYLINDER:
        on_cap = (jnp.abs(q[2]) - size[1]) > (jnp.sqrt(q[0] ** 2 + q[1] ** 2) - size[0])
        return (jnp.where(on_cap, 0.0, q[0]), jnp.where(on_cap, 0.0, q[1]),
                jnp.where(on_cap, jnp.sign(q[2]), 0.0))
    ratio = [jnp.abs(qi) / si for qi, si in zip(q, size)]
    x_face = (ratio[0] >= ratio[1]) & (ratio[0] >= ratio[2])
    y_face = ~x_face & (ratio[1] >= ratio[2])
    z_face = ~x_face & ~y_face
    return tuple(jnp.where(face, jnp.sign(qi), 0.0) for face, qi in zip((x_face, y_face, z_face), q))


# -- the camera and the frame ---------------------------------------------------------------

def camera_rays(height: int, width: int, fovy_degrees) -> jax.Array:
    """Ray directions in the camera frame [H, W, 3], scaled so the camera-axis component is -1:
    the hit parameter is then the depth mujoco.Renderer reports. Pixel centres, row 0 at top."""
    half = jnp.tan(jnp.deg2rad(fovy_degrees) / 2)
    x = (2 * (np.arange(width) + 0.5) / width - 1) * (width / height)
    y = 1 - 2 * (np.arange(height) + 0.5) / height
    xx, yy = np.meshgrid(x, y)
    return jnp.stack([xx * half, yy * half, -jnp.ones(xx.shape)], -1).astype(jnp.float32)


def _sample_sky(sky, d):
    """Cube-map lookup of world directions d [..., 3]. MuJoCo's skybox is z-up; its faces are
    stored +x, -x, +y, -y, +z, -z in OpenGL's y-up convention, rotated so +z (world up) is +y."""
    # World (x, y, z) -> OpenGL cube-map axes (x, z, -y).
    g = jnp.stack([d[..., 0], d[..., 2], -d[..., 1]], -1)
    a = jnp.abs(g)
    axis = jnp.argmax(a, -1)
    major = jnp.take_along_axis(g, axis[..., None], -1)[..., 0]
    sign_pos = major >= 0
    face = 2 * axis + jnp.where(sign_pos, 0, 1)
    gx, gy, gz = g[..., 0], g[..., 1], g[..., 2]
    m = jnp.maximum(jnp.abs(major), 1e-12)
    # OpenGL's per-face (sc, tc) selection.
    sc = jnp.select([face == 0, face == 1, face == 2, face == 3, face == 4], [-gz, gz, gx, gx, gx], -gx)
    tc = jnp.select([face == 0, face == 1, face == 2, face == 3, face == 4], [-gy, -gy, gz, -gz, -gy], -gy)
    n = sky.shape[1]
    u = jnp.clip(((sc / m + 1) / 2 * n).astype(jnp.int32), 0, n - 1)
    v = jnp.clip(((tc / m + 1) / 2 * n).astype(jnp.int32), 0, n - 1)
    return sky[face, v, u]


def render(spec: RenderSpec, model: mjx.Model, data: mjx.Data) -> Frame:
    """One camera frame of one model (vmap it over members and envs), of the state in `data`:
    kinematics and camera poses are recomputed for its qpos first (`refresh`)."""
    data = refresh(model, data)
    g = spec.geoms  # grouped by type, so each type's hits are one contiguous block
    cam_mat = data.cam_xmat[spec.camera]
    rays = camera_rays(spec.height, spec.width, model.cam_fovy[spec.camera]).reshape(-1, 3) @ cam_mat.T
    cam_pos = data.cam_xpos[spec.camera]
    ray = tuple(rays[:, i] for i in range(3))                                    # world, [P]
    xpos, xmat, size = data.geom_xpos[g], data.geom_xmat[g], model.geom_size[g]
    rel = cam_pos[None] - xpos
    # Local frame: R^T (cam - x) per geom, R^T ray per geom and pixel.
    origin = tuple(jnp.sum(xmat[:, :, i] * rel, -1)[:, None] for i in range(3))  # [G, 1]
    local_ray = tuple(sum(xmat[:, j, i][:, None] * ray[j][None] for j in range(3)) for i in range(3))
    sizes = tuple(size[:, i][:, None] for i in range(3))
    hits, normals = [], []
    for kind, start, stop in spec.type_blocks:
        pick = lambda vec: tuple(c[start:stop] for c in vec)
        p, v, sz = pick(origin), pick(local_ray), pick(sizes)
        hit = _HIT[kind](sz, p, v)
        q = tuple(pi + jnp.where(jnp.isfinite(hit), hit, 0.0) * vi for pi, vi in zip(p, v))
        hits.append(hit)
        normals.append(tuple(jnp.broadcast_to(c, hit.shape) for c in _normal(kind, sz, q)))
        if kind == _PLANE:
            plane_q = (start, q)
    t = jnp.concatenate(hits)                                                    # [G, P]
    nearest = jnp.argmin(t, 0)                                                   # [P]
    chosen = (nearest[None] == jnp.arange(len(g))[:, None]).astype(t.dtype)      # [G, P]
    pick_geom = lambda per_geom: jnp.sum(chosen * per_geom, 0)                   # [G, P] or [G, 1] -> [P]
    hit = jnp.isfinite(jnp.min(t, 0))
    depth = jnp.where(hit, pick_geom(jnp.where(jnp.isfinite(t), t, 0.0)), 0.0)
    # World normal of the chosen geom, R n.
    n_local = tuple(jnp.concatenate([n[i] for n in normals]) for i in range(3))
    n_world = tuple(pick_geom(sum(xmat[:, i, j][:, None] * n_local[j] for j in range(3))) for i in range(3))
    length = jnp.maximum(jnp.sqrt(_dot(n_world, n_world)), 1e-12)
    normal = tuple(c / length for c in n_world)
    point = tuple(cam_pos[i] + depth * ray[i] for i in range(3))
    # Per-geom material (the member's colours), then chosen per pixel.
    matid = model.geom_matid[g]
    has_mat = matid >= 0
    safe_mat = jnp.maximum(matid, 0)
    rgb_geom = jnp.where(has_mat[:, None], model.mat_rgba[safe_mat, :3], model.geom_rgba[g, :3])
    base = [pick_geom(rgb_geom[:, i][:, None]) for i in range(3)]
    if spec.plane_texture is not None:
        start, q = plane_q
        textured = np.flatnonzero(spec.plane_texture_geoms)
        on_plane = pick_geom(jnp.asarray(spec.plane_texture_geoms, t.dtype)[:, None]) > 0
        # One textured plane (checked at build): its local point for every pixel.
        k = int(textured[0]) - start
        texel = _sample_plane(spec, size[textured[0]], q[0][k], q[1][k])
        base = [jnp.where(on_plane, b * texel[..., i], b) for i, b in enumerate(base)]
    material = lambda field, default: pick_geom(jnp.where(has_mat, field[safe_mat], default)[:, None])
    specular = material(model.mat_specular, 0.5)
    shininess = material(model.mat_shininess, 0.5) * 128.0
    emission = material(model.mat_emission, 0.0)
    inv_len = 1.0 / jnp.sqrt(_dot(ray, ray))
    view = tuple(-c * inv_len for c in ray)
    colour = _shade(spec, model, data, cam_mat, point, normal, view, base, specular, shininess, emission)
    sky = _sky_image(spec, rays)
    colour = jnp.stack([jnp.where(hit, c, sky[:, i]) for i, c in enumerate(colour)], -1)
    rgb = jnp.round(jnp.clip(colour, 0.0, 1.0) * 255).astype(jnp.uint8)
    shape = (spec.height, spec.width)
    return Frame(rgb=rgb.reshape(shape + (3,)), depth=depth.reshape(shape),
                 geom=jnp.where(hit, jnp.asarray(g)[nearest], -1).astype(jnp.int32).reshape(shape))


def _sky_image(spec, rays):
    """The skybox behind each pixel [P, 3]: precomputed where the camera's orientation is
    fixed in the world (tracking cameras, cameras on the world body), else looked up."""
    if spec.sky_fixed is not None:
        return jnp.asarray(spec.sky_fixed).reshape(-1, 3)
    if spec.sky is None:
        return jnp.broadcast_to(jnp.asarray(spec.sky_rgb), rays.shape)
    return _sample_sky(jnp.asarray(spec.sky), rays)


def _sample_plane(spec, half, x, y):
    """The plane texture at local plane coordinates x, y [P], nearest texel, mapped as MuJoCo's
    renderer does: render_gl3.c's settexture sets s = rep x / 2 - 1/2, t = -rep y / 2 - 1/2
    (repeat per metre under texuniform, else per half-size), with x, y counted from the
    plane's (-x, +y) corner. The corner was measured: against mujoco.Renderer on planes of
    half-sizes 1..5, 250 x .8 and .6 x .2, only this origin matches every checker's phase."""
    tex = spec.plane_texture
    rows, cols = tex.shape[:2]
    repeat = jnp.asarray(spec.plane_texrepeat)
    if not spec.plane_texuniform:
        repeat = repeat / jnp.maximum(half[:2], 1e-6)
    s = 0.5 * repeat[0] * (x + half[0]) - 0.5
    t = -0.5 * repeat[1] * (y - half[1]) - 0.5
    u = jnp.floor((s - jnp.floor(s)) * cols).astype(jnp.int32)
    v = jnp.floor((t - jnp.floor(t)) * rows).astype(jnp.int32)
    return jnp.asarray(tex)[jnp.clip(v, 0, rows - 1), jnp.clip(u, 0, cols - 1)]


def _shade(spec, model, data, cam_mat, point, normal, view, base, specular, shininess, emission):
    """OpenGL's fixed-function lighting, as MuJoCo sets it up: per light, ambient + diffuse
    (n.l) + specular (n.h)^shininess, spot cones with their exponent, attenuation by distance.
    Vectors are (x, y, z) tuples of [P] arrays; returns the colour as an (r, g, b) tuple."""
    colour = [emission * b for b in base]

    def add(colour, ambient, diffuse, spec_rgb, to_light, strength):
        ndotl = jnp.maximum(_dot(normal, to_light), 0.0)
        half = tuple(li + vi for li, vi in zip(to_light, view))
        half_len = jnp.maximum(jnp.sqrt(_dot(half, half)), 1e-12)
        ndoth = jnp.maximum(_dot(normal, half) / half_len, 0.0)
        highlight = specular * jnp.where(ndotl > 0, ndoth ** shininess, 0.0)
        return [c + strength * (ambient[i] * b + diffuse[i] * b * ndotl + spec_rgb[i] * highlight)
                for i, (c, b) in enumerate(zip(colour, base))]

    if spec.headlight_active:
        # Directional, from the camera towards where it looks.
        towards = tuple(jnp.broadcast_to(cam_mat[i, 2], point[0].shape) for i in range(3))
        colour = add(colour, *(jnp.asarray(v) for v in spec.headlight), towards, 1.0)
    for light, kind, mode, body, target in spec.lights:
        position, direction = _light_pose(model, data, light, mode, body, target)
        if kind == int(mujoco.mjtLightType.mjLIGHT_DIRECTIONAL):
            to_light = tuple(jnp.broadcast_to(-direction[i], point[0].shape) for i in range(3))
            strength = 1.0
        else:
            offset = tuple(position[i] - point[i] for i in range(3))
            dist = jnp.maximum(jnp.sqrt(_dot(offset, offset)), 1e-12)
            to_light = tuple(c / dist for c in offset)
            att = model.light_attenuation[light]
            strength = 1.0 / (att[0] + att[1] * dist + att[2] * dist * dist)
            if kind == int(mujoco.mjtLightType.mjLIGHT_SPOT):
                cos_angle = -_dot(to_light, tuple(direction[i] for i in range(3)))
                inside = cos_angle >= jnp.cos(jnp.deg2rad(model.light_cutoff[light]))
                strength = strength * jnp.where(inside, jnp.maximum(cos_angle, 0.0) ** model.light_exponent[light], 0.0)
        colour = add(colour, model.light_ambient[light], model.light_diffuse[light],
                     model.light_specular[light], to_light, strength)
    return colour


def _light_pose(model, data, light: int, mode: int, body: int, target: int):
    """A light's world position and direction, as mj_camlight computes them (MJX's camlight
    does only the cameras)."""
    modes = mujoco.mjtCamLight
    if mode == int(modes.mjCAMLIGHT_TRACK):
        return data.xpos[body] + model.light_pos0[light], model.light_dir0[light]
    if mode == int(modes.mjCAMLIGHT_TRACKCOM):
        return data.subtree_com[body] + model.light_poscom0[light], model.light_dir0[light]
    position = data.xpos[body] + data.xmat[body] @ model.light_pos[light]
    if mode in (int(modes.mjCAMLIGHT_TARGETBODY), int(modes.mjCAMLIGHT_TARGETBODYCOM)):
        aim = data.xpos[target] if mode == int(modes.mjCAMLIGHT_TARGETBODY) else data.subtree_com[target]
        offset = aim - position
        return position, offset / jnp.maximum(jnp.linalg.norm(offset), 1e-12)
    return position, data.xmat[body] @ model.light_dir[light]


def refresh(model: mjx.Model, data: mjx.Data) -> mjx.Data:
    """Kinematics, centres of mass and camera/light poses for the current qpos: after
    `mjx.step` these lag one substep behind qpos; MuJoCo's renderer, after mj_forward, does not."""
    from mujoco.mjx._src import smooth

    data = smooth.kinematics(model, data)
    data = smooth.com_pos(model, data)
    return smooth.camlight(model, data)
