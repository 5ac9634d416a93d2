"""Batched RGB-D rendering by ray casting against MuJoCo primitive geoms, in pure JAX.

One ray per pixel, from the camera position through the pixel centre, against every rendered
geom at once: the per-type intersection kernels work on dense [G_type, P] arrays (P = H*W
pixels), so there are no Python loops over pixels and only one loop (at trace time) over the
handful of geom types present. Normals are analytic per primitive and computed only for the
winning geom of each pixel ([P] work).

Supported geom types: plane, sphere, capsule, ellipsoid, cylinder, box. Mesh, hfield and sdf
geoms are not rendered (they are listed in `RGBDCamera.skipped_geoms`).

Conventions:
    depth: metric distance from the camera plane along the optical axis (what MuJoCo's depth
        buffer gives once linearised, and what `mujoco.Renderer` returns with depth rendering
        on); pixels whose ray hits nothing, or hits beyond `far`, get `far` (default: MuJoCo's
        own far clip, `model.stat.extent * model.vis.map.zfar`).
    rgb: uint8, colour = geom rgb x (ambient + key * max(0, n.l) + head * max(0, -n.ray)), with
        `l` a fixed world-frame light direction and the "head" term a camera headlight;
        no-hit pixels are `background`. Alpha is only used to decide visibility (alpha == 0 is
        invisible, as in `mjx.ray`); visible geoms are drawn opaque.
    colours: by default the geom's rgba, or its material's rgba when the geom has a material and
        its rgba is MuJoCo's default (0.5, 0.5, 0.5, 1) -- MuJoCo's own rule. Textures are not
        drawn. The env overrides colours (LED, light bulb) by passing a full
        `geom_rgba` [ngeom, 4] (start from `RGBDCamera.default_rgba`).

Example:
    cam = RGBDCamera.create(mj_model, camera="static", height=64, width=64)
    rgb, depth = cam.render(mjx_model, mjx_data)                  # [64,64,3] u8, [64,64] f32
    rgb, depth = jax.vmap(cam.render, (None, 0))(mjx_model, batched_data)   # [B,64,64,3] ...
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from clover_jax.render.camera import Camera

GEOM_PLANE = int(mujoco.mjtGeom.mjGEOM_PLANE)
GEOM_SPHERE = int(mujoco.mjtGeom.mjGEOM_SPHERE)
GEOM_CAPSULE = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
GEOM_ELLIPSOID = int(mujoco.mjtGeom.mjGEOM_ELLIPSOID)
GEOM_CYLINDER = int(mujoco.mjtGeom.mjGEOM_CYLINDER)
GEOM_BOX = int(mujoco.mjtGeom.mjGEOM_BOX)
SUPPORTED_TYPES = (GEOM_PLANE, GEOM_SPHERE, GEOM_CAPSULE, GEOM_ELLIPSOID, GEOM_CYLINDER, GEOM_BOX)

DEFAULT_GEOMGROUP = (1, 1, 1, 0, 0, 0)  # what MuJoCo's viewer/renderer shows by default
_EPS = 1e-9


# --------------------------------------------------------------------------------------------
# intersection kernels: local-frame origins o [G, 3] (or [G, 1, 3]), directions d [G, P, 3],
# sizes [G, 3] -> distance t [G, P] along the (unit) ray, +inf where missed.
# --------------------------------------------------------------------------------------------

def _safe(x):
    return jnp.where(jnp.abs(x) < _EPS, jnp.where(x < 0, -_EPS, _EPS), x)


def _first_root(a, b, c):
    """Smaller root of a t^2 + 2 b t + c = 0 where it is real and positive, else inf."""
    disc = b * b - a * c
    t = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / _safe(a)
    return jnp.where((disc >= 0) & (t > 0), t, jnp.inf)


def _hit_plane(o, d, size):
    t = -o[..., 2] / _safe(d[..., 2])
    ok = (d[..., 2] < -_EPS) & (t > 0)
    p = o[..., :2] + t[..., None] * d[..., :2]
    half = size[:, None, :2]
    ok &= jnp.all((half <= 0) | (jnp.abs(p) <= half), axis=-1)
    return jnp.where(ok, t, jnp.inf)


def _hit_ellipsoid(o, d, size):
    inv = 1.0 / size[:, None, :]
    os_, ds = o * inv, d * inv
    return _first_root(jnp.sum(ds * ds, -1), jnp.sum(os_ * ds, -1), jnp.sum(os_ * os_, -1) - 1.0)


def _hit_capsule(o, d, size):
    r, h = size[:, None, 0], size[:, None, 1]
    a = d[..., 0] ** 2 + d[..., 1] ** 2
    b = o[..., 0] * d[..., 0] + o[..., 1] * d[..., 1]
    c = o[..., 0] ** 2 + o[..., 1] ** 2 - r * r
    t = _first_root(a, b, c)
    t = jnp.where(jnp.abs(o[..., 2] + t * d[..., 2]) <= h, t, jnp.inf)
    for sgn in (1.0, -1.0):  # the two end spheres (unit |d|, so a = 1)
        oz = o[..., 2] - sgn * h
        bb = o[..., 0] * d[..., 0] + o[..., 1] * d[..., 1] + oz * d[..., 2]
        cc = o[..., 0] ** 2 + o[..., 1] ** 2 + oz * oz - r * r
        t = jnp.minimum(t, _first_root(1.0, bb, cc))
    return t


def _hit_cylinder(o, d, size):
    r, h = size[:, None, 0], size[:, None, 1]
    a = d[..., 0] ** 2 + d[..., 1] ** 2
    b = o[..., 0] * d[..., 0] + o[..., 1] * d[..., 1]
    c = o[..., 0] ** 2 + o[..., 1] ** 2 - r * r
    t = _first_root(a, b, c)
    t = jnp.where(jnp.abs(o[..., 2] + t * d[..., 2]) <= h, t, jnp.inf)
    dz = _safe(d[..., 2])
    for sgn in (1.0, -1.0):  # the two flat caps
        tc = (sgn * h - o[..., 2]) / dz
        px, py = o[..., 0] + tc * d[..., 0], o[..., 1] + tc * d[..., 1]
        ok = (tc > 0) & (px * px + py * py <= r * r)
        t = jnp.minimum(t, jnp.where(ok, tc, jnp.inf))
    return t


def _hit_box(o, d, size):
    s = size[:, None, :]
    inv = 1.0 / _safe(d)
    t1, t2 = (-s - o) * inv, (s - o) * inv
    tnear = jnp.max(jnp.minimum(t1, t2), axis=-1)
    tfar = jnp.min(jnp.maximum(t1, t2), axis=-1)
    return jnp.where((tnear <= tfar) & (tnear > 0), tnear, jnp.inf)


_KERNELS = {GEOM_PLANE: _hit_plane, GEOM_ELLIPSOID: _hit_ellipsoid, GEOM_CAPSULE: _hit_capsule,
            GEOM_CYLINDER: _hit_cylinder, GEOM_BOX: _hit_box}


def _hit_sphere_world(origin, dirs, centres, radii):
    """Spheres need no local frame: origin [3], dirs [P, 3], centres [G, 3], radii [G] -> [G, P]."""
    oc = origin[None, :] - centres  # [G, 3]
    b = oc @ dirs.T  # [G, P]
    c = jnp.sum(oc * oc, -1, keepdims=True) - (radii * radii)[:, None]
    return _first_root(1.0, b, c)


# --------------------------------------------------------------------------------------------
# normals: per pixel, for the winning geom only
# --------------------------------------------------------------------------------------------

def _local_normal(gtype, p, size):
    """Outward normal (unnormalised) at local surface point p [P, 3] of geoms of type gtype [P]."""
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    r, h = size[:, 0], size[:, 1]
    ez = jnp.stack([jnp.zeros_like(z), jnp.zeros_like(z), jnp.ones_like(z)], -1)
    n_plane = ez
    n_sphere = p
    n_capsule = p - ez * jnp.clip(z, -h, h)[:, None]
    n_ellipsoid = p / (size * size + _EPS)
    on_cap = jnp.abs(z) / (h + _EPS) > jnp.sqrt(x * x + y * y) / (r + _EPS)
    n_cylinder = jnp.where(on_cap[:, None], ez * jnp.sign(z)[:, None],
                           jnp.stack([x, y, jnp.zeros_like(z)], -1))
    rel = jnp.abs(p) / (size + _EPS)
    face = jax.nn.one_hot(jnp.argmax(rel, -1), 3, dtype=p.dtype)
    n_box = face * jnp.sign(p)
    conds = [gtype == GEOM_PLANE, gtype == GEOM_SPHERE, gtype == GEOM_CAPSULE,
             gtype == GEOM_ELLIPSOID, gtype == GEOM_CYLINDER]
    choices = [n_plane, n_sphere, n_capsule, n_ellipsoid, n_cylinder]
    return jnp.select([c[:, None] for c in conds], choices, n_box)


def effective_rgba(mj_model: mujoco.MjModel) -> np.ndarray:
    """[ngeom, 4] float32 colours as MuJoCo draws them (material rgba unless the geom's own rgba
    is non-default); textures ignored."""
    rgba = np.array(mj_model.geom_rgba, np.float32)
    matid = np.array(mj_model.geom_matid)
    default = np.all(np.isclose(rgba, [0.5, 0.5, 0.5, 1.0]), axis=-1)
    use_mat = (matid >= 0) & default
    if use_mat.any():
        rgba[use_mat] = np.asarray(mj_model.mat_rgba, np.float32)[matid[use_mat]]
    return rgba


def _frustum_culled(mj_model: mujoco.MjModel, cam: Camera, candidates: np.ndarray) -> np.ndarray:
    """Boolean [len(candidates)]: static geom whose bounding sphere lies wholly outside the view
    frustum of a world-fixed camera (so it can never be seen)."""
    data = mujoco.MjData(mj_model)
    mujoco.mj_forward(mj_model, data)
    cpos, cmat = data.cam_xpos[cam.cam_id], data.cam_xmat[cam.cam_id].reshape(3, 3)
    k = np.asarray(cam.intrinsics)
    tx, ty = 0.5 * cam.width / k[0, 0], 0.5 * cam.height / k[1, 1]  # tan of half fov
    # inward normals of the 4 side planes (camera frame, looking along -z) + the back plane
    normals = np.array([[-1, 0, -tx], [1, 0, -tx], [0, -1, -ty], [0, 1, -ty], [0, 0, -1.0]])
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    p = (data.geom_xpos[candidates] - cpos) @ cmat  # [N, 3] camera frame
    rb = mj_model.geom_rbound[candidates]
    outside = np.any(p @ normals.T < -rb[:, None], axis=-1)
    is_plane = mj_model.geom_type[candidates] == GEOM_PLANE  # rbound 0 = infinite: never cull
    return outside & ~is_plane


@struct.dataclass
class RGBDCamera:
    """A ray-cast RGB-D camera: precomputed tables + pure `render`.

    Attributes (pytree leaves):
        camera: the `Camera` (rays in the camera frame, intrinsics).
        geom_ids: [G] int32 rendered geom ids, grouped by type (see `type_slices`).
        geom_types: [G] int32 their MuJoCo geom types.
        geom_sizes: [G, 3] float32 their sizes (used unless `render(use_model_sizes=True)`).
        default_rgba: [ngeom, 4] float32 colours as MuJoCo draws them (`effective_rgba`).
        light_dir: [3] unit world direction towards the key light.
        background: [3] float32 rgb in [0, 1] for pixels that hit nothing.
    Static:
        type_slices: ((geom_type, start, stop), ...) runs of `geom_ids` by type.
        far: depth value of "no hit" (and the far clip).
        ambient, key, head: shading weights.
        skipped_geoms: geom ids of visible geoms of unsupported types (mesh, hfield, ...).
        culled_geoms: static geom ids dropped because they can never be in view.
    """

    camera: Camera
    geom_ids: jax.Array
    geom_types: jax.Array
    geom_sizes: jax.Array
    default_rgba: jax.Array
    light_dir: jax.Array
    background: jax.Array
    type_slices: tuple = struct.field(pytree_node=False)
    far: float = struct.field(pytree_node=False)
    ambient: float = struct.field(pytree_node=False, default=0.3)
    key: float = struct.field(pytree_node=False, default=0.55)
    head: float = struct.field(pytree_node=False, default=0.25)
    skipped_geoms: tuple = struct.field(pytree_node=False, default=())
    culled_geoms: tuple = struct.field(pytree_node=False, default=())

    @property
    def height(self) -> int:
        return self.camera.height

    @property
    def width(self) -> int:
        return self.camera.width

    @staticmethod
    def create(
        mj_model: mujoco.MjModel,
        camera: str | int = "static",
        height: int = 64,
        width: int | None = None,
        *,
        geomgroup: Sequence[int] = DEFAULT_GEOMGROUP,
        geom_ids: Sequence[int] | None = None,
        far: float | None = None,
        light_dir: Sequence[float] = (0.3, -0.4, 1.0),
        background: Sequence[float] = (0.08, 0.08, 0.1),
        ambient: float = 0.3,
        key: float = 0.55,
        head: float = 0.25,
        cull_static: bool = True,
    ) -> "RGBDCamera":
        """Builds the renderer (numpy, once).

        Args:
            mj_model: the MuJoCo model (the mjx model passed to `render` must come from it).
            camera: camera name (or id). Unknown names raise ValueError listing the cameras.
            height, width: resolution in pixels (width defaults to height); must be positive.
            geomgroup: MuJoCo-style 6-entry group mask (default: groups 0-2, MuJoCo's default
                visual groups). Ignored when `geom_ids` is given.
            geom_ids: explicit list of geom ids to render instead of the group filter.
            far: "no hit" depth and far clip (default `stat.extent * vis.map.zfar`, MuJoCo's).
            light_dir: world direction towards the key light (normalised here).
            background: rgb in [0, 1] of no-hit pixels.
            ambient, key, head: shading weights (ambient, key light, camera headlight).
            cull_static: drop world-welded geoms outside the view of a world-fixed camera.
        """
        width = height if width is None else width
        cam = Camera.create(mj_model, camera, height, width)
        ngeom = mj_model.ngeom
        rgba = effective_rgba(mj_model)
        if geom_ids is None:
            mask = np.asarray(geomgroup, bool)
            if mask.size < 6:
                mask = np.concatenate([mask, np.zeros(6 - mask.size, bool)])
            sel = mask[np.clip(mj_model.geom_group, 0, 5)] & (rgba[:, 3] > 0)
            ids = np.nonzero(sel)[0]
        else:
            ids = np.asarray(geom_ids, np.int64).reshape(-1)
            if ids.size and (ids.min() < 0 or ids.max() >= ngeom):
                raise ValueError(f"geom_ids must be in [0, {ngeom}), got {ids.tolist()}")
        gtype = np.asarray(mj_model.geom_type)[ids]
        supported = np.isin(gtype, SUPPORTED_TYPES)
        skipped = tuple(int(i) for i in ids[~supported])
        ids = ids[supported]
        culled = ()
        cam_body = mj_model.cam_bodyid[cam.cam_id]
        cam_fixed = (mj_model.cam_mode[cam.cam_id] == int(mujoco.mjtCamLight.mjCAMLIGHT_FIXED)
                     and mj_model.body_weldid[cam_body] == 0)
        if cull_static and cam_fixed and ids.size:
            static = mj_model.body_weldid[mj_model.geom_bodyid[ids]] == 0
            drop = np.zeros(ids.size, bool)
            drop[static] = _frustum_culled(mj_model, cam, ids[static])
            culled = tuple(int(i) for i in ids[drop])
            ids = ids[~drop]
        if ids.size == 0:
            raise ValueError("no geom to render (check geomgroup / geom_ids / alpha)")
        gtype = np.asarray(mj_model.geom_type)[ids]
        order = np.argsort(gtype, kind="stable")
        ids, gtype = ids[order], gtype[order]
        slices, start = [], 0
        for t in np.unique(gtype):
            n = int(np.sum(gtype == t))
            slices.append((int(t), start, start + n))
            start += n
        if far is None:
            far = float(mj_model.stat.extent * mj_model.vis.map.zfar)
        l = np.asarray(light_dir, np.float64)
        return RGBDCamera(
            camera=cam,
            geom_ids=jnp.asarray(ids, jnp.int32),
            geom_types=jnp.asarray(gtype, jnp.int32),
            geom_sizes=jnp.asarray(mj_model.geom_size[ids], jnp.float32),
            default_rgba=jnp.asarray(rgba, jnp.float32),
            light_dir=jnp.asarray(l / np.linalg.norm(l), jnp.float32),
            background=jnp.asarray(background, jnp.float32),
            type_slices=tuple(slices),
            far=float(far), ambient=float(ambient), key=float(key), head=float(head),
            skipped_geoms=skipped, culled_geoms=culled,
        )

    # ----------------------------------------------------------------------------------------

    def cast(self, mjx_data, geom_sizes: jax.Array | None = None):
        """Ray-casts all pixels. Returns (t [P] ray distance, inf = miss; k [P] winner index
        into `geom_ids`; origin [3]; dirs [P, 3] world unit directions). Unbatched."""
        sizes = self.geom_sizes if geom_sizes is None else geom_sizes
        origin, dirs = self.camera.world_rays(mjx_data)
        xpos = mjx_data.geom_xpos[self.geom_ids]  # [G, 3]
        xmat = mjx_data.geom_xmat[self.geom_ids]  # [G, 3, 3]
        ts = []
        for gtype, a, b in self.type_slices:
            if gtype == GEOM_SPHERE:
                ts.append(_hit_sphere_world(origin, dirs, xpos[a:b], sizes[a:b, 0]))
                continue
            rot = xmat[a:b]
            o = jnp.einsum("gji,gj->gi", rot, origin[None, :] - xpos[a:b])[:, None, :]
            d = jnp.einsum("pj,gji->gpi", dirs, rot)
            ts.append(_KERNELS[gtype](o, d, sizes[a:b]))
        t_all = jnp.concatenate(ts, axis=0) if len(ts) > 1 else ts[0]  # [G, P]
        k = jnp.argmin(t_all, axis=0)
        t = jnp.min(t_all, axis=0)
        return t, k, origin, dirs

    def shade(self, mjx_data, t, k, origin, dirs, geom_rgba=None, geom_sizes=None):
        """Turns a cast (see `cast`) into (rgb uint8 [H, W, 3], depth float32 [H, W])."""
        sizes = self.geom_sizes if geom_sizes is None else geom_sizes
        h, w = self.camera.height, self.camera.width
        depth = t * self.camera.axis_cos
        hit = depth < self.far  # inf (miss) fails too
        depth = jnp.where(hit, depth, self.far)
        gid = self.geom_ids[k]
        xpos, xmat = mjx_data.geom_xpos[gid], mjx_data.geom_xmat[gid]  # [P, 3], [P, 3, 3]
        p_world = origin[None, :] + jnp.where(hit, t, 0.0)[:, None] * dirs
        p_local = jnp.einsum("pji,pj->pi", xmat, p_world - xpos)
        n = jnp.einsum("pij,pj->pi", xmat, _local_normal(self.geom_types[k], p_local, sizes[k]))
        n = n / (jnp.linalg.norm(n, axis=-1, keepdims=True) + _EPS)
        n = jnp.where(jnp.sum(n * dirs, -1, keepdims=True) > 0, -n, n)  # face the camera
        lam = (self.ambient + self.key * jnp.maximum(n @ self.light_dir, 0.0)
               + self.head * jnp.maximum(-jnp.sum(n * dirs, -1), 0.0))
        rgba = self.default_rgba if geom_rgba is None else geom_rgba
        col = rgba[gid, :3] * lam[:, None]
        col = jnp.where(hit[:, None], col, self.background[None, :])
        rgb = jnp.round(jnp.clip(col, 0.0, 1.0) * 255.0).astype(jnp.uint8)
        return rgb.reshape(h, w, 3), depth.reshape(h, w).astype(jnp.float32)

    def render(self, mjx_model=None, mjx_data=None, geom_rgba: jax.Array | None = None,
               use_model_sizes: bool = False):
        """Renders one environment.

        Args:
            mjx_model: the mjx Model (only read when `use_model_sizes`; may be None).
            mjx_data: the mjx Data after kinematics (`geom_xpos`, `geom_xmat`, `cam_xpos`,
                `cam_xmat` must be current, e.g. after `mjx.forward` / `mjx.step`).
            geom_rgba: optional [ngeom, 4] colour table (default `default_rgba`).
            use_model_sizes: read geom sizes from `mjx_model.geom_size` (for randomised sizes)
                instead of the sizes captured at construction.
        Returns:
            rgb [H, W, 3] uint8 and depth [H, W] float32 (metres along the optical axis; `far`
            where nothing is hit). Use `jax.vmap(cam.render, (None, 0))` for [B, H, W, ...].
        """
        if mjx_data is None:
            raise ValueError("render needs the mjx Data")
        sizes = mjx_model.geom_size[self.geom_ids] if use_model_sizes else None
        t, k, origin, dirs = self.cast(mjx_data, sizes)
        return self.shade(mjx_data, t, k, origin, dirs, geom_rgba, sizes)

    def render_mjx_ray(self, mjx_model, mjx_data, geom_rgba: jax.Array | None = None):
        """The same picture using `mujoco.mjx.ray` per pixel (vmapped) for the intersections;
        kept for comparison (benchmarks). Cylinders are invisible to `mjx.ray`. Renders every
        geom `mjx.ray` sees through a (1, 1, 1, 0, 0, 0)-style group filter."""
        from mujoco import mjx

        origin, dirs = self.camera.world_rays(mjx_data)
        ids_np = np.asarray(self.geom_ids)
        groups = np.zeros(6, np.uint8)
        groups[np.unique(np.clip(np.asarray(mjx_model.geom_group)[ids_np], 0, 5))] = 1
        dist, gid = jax.vmap(lambda v: mjx.ray(mjx_model, mjx_data, origin, v, tuple(groups)))(dirs)
        lut = np.zeros(mjx_model.ngeom, np.int32)
        lut[ids_np] = np.arange(ids_np.size)
        k = jnp.asarray(lut)[jnp.maximum(gid, 0)]
        t = jnp.where(gid < 0, jnp.inf, dist)
        return self.shade(mjx_data, t, k, origin, dirs, geom_rgba)


def render_batch(cam: RGBDCamera, mjx_model, mjx_data, geom_rgba=None):
    """vmapped `cam.render` over a leading env axis of `mjx_data` (and of `geom_rgba` if it is
    [B, ngeom, 4]). Returns rgb [B, H, W, 3] uint8, depth [B, H, W] float32."""
    if geom_rgba is None:
        return jax.vmap(lambda d: cam.render(mjx_model, d))(mjx_data)
    ax = 0 if geom_rgba.ndim == 3 else None
    return jax.vmap(lambda d, c: cam.render(mjx_model, d, c), (0, ax))(mjx_data, geom_rgba)
