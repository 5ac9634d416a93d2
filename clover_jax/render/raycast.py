"""Batched RGB-D rendering by ray casting against MuJoCo primitive geoms, in pure JAX.

One ray per pixel, from the camera position through the pixel centre, against every rendered
geom at once: the per-type intersection kernels work on dense [G_type, P] arrays (P = H*W
pixels), so there are no Python loops over pixels and only one loop (at trace time) over the
handful of geom types present. Normals are analytic per primitive and computed only for the
winning geom of each pixel ([P] work).

What makes it fast on CPU (measured, see benchmarks/render_throughput.py):
    * struct-of-arrays kernels ([G, P] per component, never a trailing axis of 3) so that XLA
      fuses each type's intersection and its min over geoms into one loop;
    * the argmin rides along the min: the geom index is packed into the low mantissa bits of
      the distance (`_pack`), one integer min instead of XLA's variadic argmin reduce (2x);
    * hits on world-welded geoms seen by a world-fixed camera are computed once at
      construction (`static_key`), so only moving geoms are cast per frame;
    * shading gathers one table row per pixel and sits behind an optimisation barrier so XLA
      does not recompute it per colour channel;
    * optional screen-tile culling (`tile`, `max_per_tile`), off by default.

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
# intersection kernels, struct-of-arrays so that XLA fuses each into one loop over [G, P]:
# o = (ox, oy, oz) local ray origins, each [G, 1]; d = (dx, dy, dz) local unit directions, each
# [G, P]; s = (s0, s1, s2) geom sizes, each [G, 1] -> distance t [G, P] along the ray, inf = miss.
# --------------------------------------------------------------------------------------------

def _safe(x):
    return jnp.where(jnp.abs(x) < _EPS, jnp.where(x < 0, -_EPS, _EPS), x)


def _first_root(a, b, c):
    """Smaller root of a t^2 + 2 b t + c = 0 where it is real and positive, else inf."""
    disc = b * b - a * c
    t = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / _safe(a)
    return jnp.where((disc >= 0) & (t > 0), t, jnp.inf)


def _first_root_unit(b, c):
    """Same with a = 1 (unit direction)."""
    disc = b * b - c
    t = -b - jnp.sqrt(jnp.maximum(disc, 0.0))
    return jnp.where((disc >= 0) & (t > 0), t, jnp.inf)


def _hit_plane(o, d, s):
    (ox, oy, oz), (dx, dy, dz) = o, d
    t = -oz / _safe(dz)
    ok = (dz < -_EPS) & (t > 0)
    px, py = ox + t * dx, oy + t * dy
    ok &= ((s[0] <= 0) | (jnp.abs(px) <= s[0])) & ((s[1] <= 0) | (jnp.abs(py) <= s[1]))
    return jnp.where(ok, t, jnp.inf)


def _hit_ellipsoid(o, d, s):
    ox, oy, oz = o[0] / s[0], o[1] / s[1], o[2] / s[2]
    dx, dy, dz = d[0] / s[0], d[1] / s[1], d[2] / s[2]
    return _first_root(dx * dx + dy * dy + dz * dz, ox * dx + oy * dy + oz * dz,
                       ox * ox + oy * oy + oz * oz - 1.0)


def _side(o, d, r, h):
    """Entry distance into the infinite z-cylinder of radius r, kept where |z| <= h."""
    (ox, oy, oz), (dx, dy, dz) = o, d
    t = _first_root(dx * dx + dy * dy, ox * dx + oy * dy, ox * ox + oy * oy - r * r)
    return jnp.where(jnp.abs(oz + t * dz) <= h, t, jnp.inf)


def _hit_capsule(o, d, s):
    (ox, oy, oz), (dx, dy, dz) = o, d
    r, h = s[0], s[1]
    t = _side(o, d, r, h)
    bxy, cxy = ox * dx + oy * dy, ox * ox + oy * oy - r * r
    for sgn in (1.0, -1.0):  # the two end spheres
        z = oz - sgn * h
        t = jnp.minimum(t, _first_root_unit(bxy + z * dz, cxy + z * z))
    return t


def _hit_cylinder(o, d, s):
    (ox, oy, oz), (dx, dy, dz) = o, d
    r, h = s[0], s[1]
    t = _side(o, d, r, h)
    inv = 1.0 / _safe(dz)
    for sgn in (1.0, -1.0):  # the two flat caps
        tc = (sgn * h - oz) * inv
        px, py = ox + tc * dx, oy + tc * dy
        t = jnp.minimum(t, jnp.where((tc > 0) & (px * px + py * py <= r * r), tc, jnp.inf))
    return t


def _hit_box(o, d, s):
    tnear, tfar = None, None
    for oi, di, si in zip(o, d, s):  # slab test, axis by axis
        # plain 1/d: d = 0 gives +-inf slabs (right), or NaN when the ray lies exactly in a face
        # plane, and NaN fails the final test (a miss on that measure-zero grazing ray)
        inv = 1.0 / di
        t1, t2 = (-si - oi) * inv, (si - oi) * inv
        lo, hi = jnp.minimum(t1, t2), jnp.maximum(t1, t2)
        tnear = lo if tnear is None else jnp.maximum(tnear, lo)
        tfar = hi if tfar is None else jnp.minimum(tfar, hi)
    return jnp.where((tnear <= tfar) & (tnear > 0), tnear, jnp.inf)


def _hit_sphere_local(o, d, s):
    (ox, oy, oz), (dx, dy, dz) = o, d
    return _first_root_unit(ox * dx + oy * dy + oz * dz, ox * ox + oy * oy + oz * oz - s[0] * s[0])


_KERNELS = {GEOM_SPHERE: _hit_sphere_local, GEOM_PLANE: _hit_plane, GEOM_ELLIPSOID: _hit_ellipsoid, GEOM_CAPSULE: _hit_capsule,
            GEOM_CYLINDER: _hit_cylinder, GEOM_BOX: _hit_box}


def _hit_sphere_world(origin, dirs, centres, radii):
    """Spheres need no local frame: origin [3], dirs [P, 3], centres [G, 3], radii [G] -> [G, P]."""
    oc = origin[None, :] - centres  # [G, 3]
    b = (oc[:, 0:1] * dirs[None, :, 0] + oc[:, 1:2] * dirs[None, :, 1]
         + oc[:, 2:3] * dirs[None, :, 2])
    c = jnp.sum(oc * oc, -1, keepdims=True) - (radii * radii)[:, None]
    return _first_root_unit(b, c)


def _index_bits(n: int) -> int:
    return max(1, int(np.ceil(np.log2(max(n, 2)))))


def _pack(t: jax.Array, idx: jax.Array, bits: int) -> jax.Array:
    """Packs geom indices into the low mantissa bits of non-negative distances (int32 keys).

    Non-negative float32 values order like their int32 bit patterns, so an integer min over keys
    is a min over distances that carries the argmin along: one plain fused reduction instead of
    XLA's variadic argmin reduce. The price is truncating the distance's relative precision to
    2^(bits-23) (1.5e-5 for up to 64 geoms: 30 um at 2 m). +inf stays +inf after unpacking.
    """
    mask = (1 << bits) - 1
    return (jax.lax.bitcast_convert_type(t, jnp.int32) & ~mask) | idx


def _unpack(key: jax.Array, bits: int) -> tuple[jax.Array, jax.Array]:
    mask = (1 << bits) - 1
    return jax.lax.bitcast_convert_type(key & ~mask, jnp.float32), key & mask


def cast_geoms(type_slices, origin, dirs, xpos, xmat, sizes, bits: int | None = None):
    """Nearest hit over a set of geoms grouped by type.

    Args:
        type_slices: ((geom_type, start, stop), ...) runs of the geom axis by type.
        origin: [3] world ray origin (the camera); dirs: [P, 3] world unit directions.
        xpos [G, 3], xmat [G, 3, 3], sizes [G, 3]: the geoms' world poses and sizes.
        bits: index bits of the packed keys (default: enough for G).
    Returns:
        key [P] int32: packed (distance, geom index) of the nearest hit, see `_pack`/`_unpack`;
        the distance is +inf where the ray misses everything.
    Each type's [g, P] intersection and its min over g fuse into one loop; no [G, P] array is
    materialised.
    """
    bits = _index_bits(xpos.shape[0]) if bits is None else bits
    best = None
    for gtype, a, b in type_slices:
        if gtype == GEOM_SPHERE:
            t = _hit_sphere_world(origin, dirs, xpos[a:b], sizes[a:b, 0])
        else:
            rot = xmat[a:b]  # [g, 3, 3], columns = geom axes in world
            rel = origin[None, :] - xpos[a:b]
            o = tuple(jnp.sum(rel * rot[:, :, i], -1)[:, None] for i in range(3))  # R^T (c - x)
            d = tuple(rot[:, 0, i][:, None] * dirs[None, :, 0]
                      + rot[:, 1, i][:, None] * dirs[None, :, 1]
                      + rot[:, 2, i][:, None] * dirs[None, :, 2] for i in range(3))  # R^T dir
            s = tuple(sizes[a:b, i][:, None] for i in range(3))
            t = _KERNELS[gtype](o, d, s)
        key = jnp.min(_pack(t, jnp.arange(a, b, dtype=jnp.int32)[:, None], bits), axis=0)
        best = key if best is None else jnp.minimum(best, key)
    return best


def obb_half_extents(mj_model: mujoco.MjModel, ids: np.ndarray) -> np.ndarray:
    """[G, 3] half extents of each geom's local-frame bounding box (inf for planes)."""
    size = np.asarray(mj_model.geom_size, np.float64)[ids]
    gtype = np.asarray(mj_model.geom_type)[ids]
    r, h = size[:, 0], size[:, 1]
    out = size.copy()
    out[gtype == GEOM_SPHERE] = np.stack([r, r, r], -1)[gtype == GEOM_SPHERE]
    out[gtype == GEOM_CAPSULE] = np.stack([r, r, h + r], -1)[gtype == GEOM_CAPSULE]
    out[gtype == GEOM_CYLINDER] = np.stack([r, r, h], -1)[gtype == GEOM_CYLINDER]
    out[gtype == GEOM_PLANE] = np.inf
    return out


@struct.dataclass
class Tiles:
    """Screen tiles for culling the geoms cast at render time.

    Each geom's local bounding box is projected (its 8 corners) to a pixel rectangle; a tile
    intersects only the geoms whose rectangle contains one of its pixel centres. That is
    conservative (the projection of a box lies inside the rectangle of its projected corners)
    and much tighter than bounding spheres for the flat boxes of the desk.

    Attributes:
        dirs_cam: [T, Pt, 3] the tile's pixel ray directions (camera frame), Pt = tile^2.
        bounds: [T, 4] float32 (col_min, col_max, row_min, row_max) of its pixel centres.
        to_pixels: [P] int32, pixel p's position in the flattened [T * Pt] tile order.
        corners: [G, 8, 3] local bounding-box corners of the rendered geoms (0 for planes).
        unbounded: [G] bool, geoms that are never culled (planes).
        focal, cx, cy: intrinsics (pixels).
    """

    dirs_cam: jax.Array
    bounds: jax.Array
    to_pixels: jax.Array
    corners: jax.Array
    unbounded: jax.Array
    focal: float = struct.field(pytree_node=False)
    cx: float = struct.field(pytree_node=False)
    cy: float = struct.field(pytree_node=False)

    @staticmethod
    def create(cam: Camera, tile: int, half_extents: np.ndarray) -> "Tiles":
        height, width = cam.height, cam.width
        ty, tx = height // tile, width // tile
        pix = np.arange(height * width).reshape(ty, tile, tx, tile).transpose(0, 2, 1, 3)
        pix = pix.reshape(ty * tx, tile * tile)  # [T, Pt] pixel ids, tile-major
        rows, cols = pix // width + 0.5, pix % width + 0.5
        bounds = np.stack([cols.min(1), cols.max(1), rows.min(1), rows.max(1)], -1)
        to_pixels = np.empty(height * width, np.int64)
        to_pixels[pix.reshape(-1)] = np.arange(pix.size)
        unbounded = ~np.all(np.isfinite(half_extents), -1)
        signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64)
        corners = np.where(unbounded[:, None, None], 0.0, signs[None] * np.where(
            np.isfinite(half_extents), half_extents, 0.0)[:, None, :])
        k = np.asarray(cam.intrinsics)
        return Tiles(dirs_cam=jnp.asarray(np.asarray(cam.ray_dirs_cam)[pix], jnp.float32),
                     bounds=jnp.asarray(bounds, jnp.float32),
                     to_pixels=jnp.asarray(to_pixels, jnp.int32),
                     corners=jnp.asarray(corners, jnp.float32),
                     unbounded=jnp.asarray(unbounded),
                     focal=float(k[0, 0]), cx=float(k[0, 2]), cy=float(k[1, 2]))

    def overlap(self, a: int, b: int, origin, cam_rot, xpos, xmat) -> jax.Array:
        """[T, b - a] bool: tile meets the screen rectangle of geom (a..b)'s bounding box."""
        c = self.corners[a:b]  # [g, 8, 3] local
        rot = xmat[a:b]
        world = xpos[a:b, None, :] + jnp.sum(rot[:, None, :, :] * c[:, :, None, :], -1)  # [g,8,3]
        rel = world - origin
        pc = [jnp.sum(rel * cam_rot[:, i], -1) for i in range(3)]  # camera frame, [g, 8]
        depth = -pc[2]
        front = jnp.all(depth > 1e-3, -1)  # a corner behind the camera: no culling
        inv = 1.0 / jnp.where(depth > 1e-3, depth, 1.0)
        u = self.cx + self.focal * pc[0] * inv
        v = self.cy - self.focal * pc[1] * inv
        umin, umax, vmin, vmax = u.min(-1), u.max(-1), v.min(-1), v.max(-1)
        bd = self.bounds
        hit = ((umax[None, :] >= bd[:, 0:1]) & (umin[None, :] <= bd[:, 1:2])
               & (vmax[None, :] >= bd[:, 2:3]) & (vmin[None, :] <= bd[:, 3:4]))
        return hit | ~front[None, :] | self.unbounded[None, a:b]


def cast_geoms_tiled(type_slices, per_tile, tiles: Tiles, origin, cam_rot, xpos, xmat, sizes,
                     bits: int):
    """`cast_geoms` with screen-tile culling: per tile and geom type, only the `per_tile`
    nearest geoms whose projected bounding box covers a pixel centre of the tile are
    intersected.

    Exact when no tile meets more than `per_tile` geoms of one type (see
    `RGBDCamera.tile_overflow`); beyond that the farthest candidates of the tile are dropped.
    Returns key [P] int32 as `cast_geoms` does.
    """
    col = lambda a, i: a[..., i:i + 1]
    dc = tiles.dirs_cam
    dirs = col(dc, 0) * cam_rot[:, 0] + col(dc, 1) * cam_rot[:, 1] + col(dc, 2) * cam_rot[:, 2]
    best = None
    for (gtype, a, b), k in zip(type_slices, per_tile):
        g = b - a
        overlap = tiles.overlap(a, b, origin, cam_rot, xpos, xmat)  # [T, g]
        dist = jnp.sqrt(jnp.sum((xpos[a:b] - origin[None, :]) ** 2, -1))
        o_all = jnp.stack([jnp.sum((origin[None, :] - xpos[a:b]) * xmat[a:b][:, :, i], -1)
                           for i in range(3)], -1)  # [g, 3] R^T (c - x)
        params = jnp.concatenate([o_all, xmat[a:b].reshape(g, 9), sizes[a:b]], -1)  # [g, 15]
        if k < g:
            # rank each overlapping geom in its tile (nearest centre first, ties by index) and
            # gather the k best; no lax.top_k (slow on CPU at these tiny sizes)
            score = jnp.where(overlap, dist[None, :], jnp.inf)  # [T, g]
            idx = jnp.arange(g)
            before = (score[:, None, :] < score[:, :, None]) | (
                (score[:, None, :] == score[:, :, None]) & (idx[None, None, :] < idx[None, :, None]))
            rank = jnp.sum(before, -1)  # [T, g]
            hit_j = (rank[None, :, :] == jnp.arange(k)[:, None, None]) & overlap[None]  # [k, T, g]
            sel = jnp.sum(jnp.where(hit_j, idx, 0), -1)  # [k, T]
            valid = jnp.any(hit_j, -1)
        else:
            sel = jnp.broadcast_to(jnp.arange(g)[:, None], (g, overlap.shape[0]))
            valid = overlap.T  # [g, T]
        chosen = jnp.take(params, sel, axis=0)  # [k, T, 15]; geom axis major, like cast_geoms
        o = tuple(chosen[..., i:i + 1] for i in range(3))  # [k, T, 1]
        d = tuple(chosen[..., 3 + i:4 + i] * dirs[None, :, :, 0]
                  + chosen[..., 6 + i:7 + i] * dirs[None, :, :, 1]
                  + chosen[..., 9 + i:10 + i] * dirs[None, :, :, 2] for i in range(3))  # [k, T, Pt]
        sz = tuple(chosen[..., 12 + i:13 + i] for i in range(3))
        t = jnp.where(valid[..., None], _KERNELS[gtype](o, d, sz), jnp.inf)
        key = jnp.min(_pack(t, (a + sel)[..., None].astype(jnp.int32), bits), axis=0)  # [T, Pt]
        best = key if best is None else jnp.minimum(best, key)
    return best.reshape(-1)[tiles.to_pixels]


def tile_overlap_counts(type_slices, tiles: Tiles, origin, cam_rot, xpos, xmat) -> jax.Array:
    """[n_types, T] int32: how many geoms of each type each tile meets."""
    return jnp.stack([jnp.sum(tiles.overlap(a, b, origin, cam_rot, xpos, xmat), axis=1)
                      for _, a, b in type_slices]).astype(jnp.int32)


# --------------------------------------------------------------------------------------------
# normals: per pixel, for the winning geom only
# --------------------------------------------------------------------------------------------

def _local_normal(gtype, p, size):
    """Outward normal (unnormalised) at local surface points of geoms of type gtype [P].

    p = (x, y, z) and size = (s0, s1, s2) are tuples of [P] arrays (struct-of-arrays: XLA's CPU
    reductions over a trailing axis of 3 are slow); returns a tuple (nx, ny, nz).
    """
    x, y, z = p
    s0, s1, s2 = size
    zero, one = jnp.zeros_like(z), jnp.ones_like(z)
    # capsule: p minus its projection on the axis segment; cylinder: side or cap
    zc = z - jnp.clip(z, -s1, s1)
    on_cap = jnp.abs(z) * s0 > jnp.sqrt(x * x + y * y) * s1
    # box: the face whose normalised coordinate is largest
    ax, ay, az = jnp.abs(x) / (s0 + _EPS), jnp.abs(y) / (s1 + _EPS), jnp.abs(z) / (s2 + _EPS)
    fx = (ax >= ay) & (ax >= az)
    fy = ~fx & (ay >= az)
    fz = ~fx & ~fy
    is_ = lambda t: gtype == t

    def pick(plane, ellipsoid, cylinder, box, capsule, default):
        # nested where, not jnp.select (which lowers to an argmax reduce over the conditions)
        out = jnp.where(is_(GEOM_CAPSULE), capsule, default)
        out = jnp.where(is_(GEOM_BOX), box, out)
        out = jnp.where(is_(GEOM_CYLINDER), cylinder, out)
        out = jnp.where(is_(GEOM_ELLIPSOID), ellipsoid, out)
        return jnp.where(is_(GEOM_PLANE), plane, out)

    # sphere: p itself (the default); capsule: p minus its projection on the axis segment
    nx = pick(zero, x / (s0 * s0 + _EPS), jnp.where(on_cap, zero, x), jnp.where(fx, jnp.sign(x), zero), x, x)
    ny = pick(zero, y / (s1 * s1 + _EPS), jnp.where(on_cap, zero, y), jnp.where(fy, jnp.sign(y), zero), y, y)
    nz = pick(one, z / (s2 * s2 + _EPS), jnp.where(on_cap, jnp.sign(z), zero), jnp.where(fz, jnp.sign(z), zero),
              zc, z)
    return nx, ny, nz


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
        geom_ids: [G] int32 rendered geom ids: the moving ones grouped by type (see
            `type_slices`), then the static ones (see `all_slices`).
        geom_types: [G] int32 their MuJoCo geom types.
        geom_sizes: [G, 3] float32 their sizes (used unless `render(use_model_sizes=True)`).
        default_rgba: [ngeom, 4] float32 colours as MuJoCo draws them (`effective_rgba`).
        light_dir: [3] unit world direction towards the key light.
        background: [3] float32 rgb in [0, 1] for pixels that hit nothing.
        static_key: [P] int32 or None: the packed nearest hit (see `_pack`) over the static
            geoms, precomputed at construction when the camera and those geoms are welded to the
            world (`static_cache=True`); render then only casts the moving geoms.
    Static:
        type_slices: ((geom_type, start, stop), ...) runs of `geom_ids` by type that are cast
            at render time (all of them when there is no static cache).
        all_slices: the same runs over every rendered geom.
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
    static_key: jax.Array | None
    tiles: Tiles | None
    type_slices: tuple = struct.field(pytree_node=False)
    tile_k: tuple = struct.field(pytree_node=False)
    all_slices: tuple = struct.field(pytree_node=False)
    far: float = struct.field(pytree_node=False)
    ambient: float = struct.field(pytree_node=False, default=0.25)
    key: float = struct.field(pytree_node=False, default=0.55)
    head: float = struct.field(pytree_node=False, default=0.2)
    skipped_geoms: tuple = struct.field(pytree_node=False, default=())
    culled_geoms: tuple = struct.field(pytree_node=False, default=())
    supersample: int = struct.field(pytree_node=False, default=1)

    @property
    def height(self) -> int:
        """Output rows (the ray grid `camera` has `supersample` times as many)."""
        return self.camera.height // self.supersample

    @property
    def width(self) -> int:
        return self.camera.width // self.supersample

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
        ambient: float = 0.25,
        key: float = 0.55,
        head: float = 0.2,
        cull_static: bool = True,
        static_cache: bool = True,
        tile: int = 0,
        max_per_tile: int = 8,
        supersample: int = 1,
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
            ambient, key, head: shading weights (ambient, key light, camera headlight); they sum
                to 1 so a white face lit head-on by both lights is not clipped.
            cull_static: drop world-welded geoms outside the view of a world-fixed camera.
            tile, max_per_tile: screen-tile culling of the geoms cast at render time: per
                `tile` x `tile` pixel tile (a divisor of H and W is used; 0 = off) and geom type,
                only the `max_per_tile` nearest geoms whose projected bounding box covers one
                of the tile's pixel centres are intersected. Exact while no tile meets more (`tile_overflow` tells);
                beyond that the farthest are dropped. Types with <= max_per_tile geoms are
                never dropped. Off by default: on the play table (27 moving geoms, 64 px, B=16,
                2 CPU cores) it paid only at max_per_tile=4 (2.2x), which drops geoms in
                cluttered tiles; at 6-8 it was no faster than the dense cast.
            static_cache: with a world-fixed camera, precompute the hits on world-welded geoms
                once (assumes the camera pose and those geoms are never changed in the model).
            supersample: s >= 1 rays per pixel along each axis (s * s per pixel), averaged (a box
                filter) into the output colour and depth. At 64 px an edge then moves the pixel
                values it crosses gradually instead of in whole-pixel jumps, so a small rotation of
                a thin part (the gripper's yaw) changes the image; cost grows with s * s.
        """
        width = height if width is None else width
        if isinstance(supersample, bool) or int(supersample) != supersample or supersample < 1:
            raise ValueError(f"supersample must be an integer >= 1 (rays per pixel along each axis), got {supersample!r}")
        supersample = int(supersample)
        cam = Camera.create(mj_model, camera, height, width)  # checks the resolution and the camera
        if supersample > 1:
            cam = Camera.create(mj_model, camera, height * supersample, width * supersample)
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
        moving = mj_model.body_weldid[mj_model.geom_bodyid[ids]] != 0
        cache = bool(static_cache and cam_fixed and (~moving).any())
        group = np.where(moving | (not cache), 0, 1)  # moving geoms first, then static ones
        order = np.lexsort((gtype, group))
        ids, gtype, group = ids[order], gtype[order], group[order]
        all_slices, cast_slices, start = [], [], 0
        for g in (0, 1):
            for t in np.unique(gtype[group == g]):
                n = int(np.sum((gtype == t) & (group == g)))
                all_slices.append((int(t), start, start + n))
                if g == 0:
                    cast_slices.append((int(t), start, start + n))
                start += n
        if far is None:
            far = float(mj_model.stat.extent * mj_model.vis.map.zfar)
        static_key = None
        if cache:
            data = mujoco.MjData(mj_model)
            mujoco.mj_forward(mj_model, data)
            n_moving = int(np.sum(group == 0))
            static_slices = tuple(sl for sl in all_slices if sl[1] >= n_moving)
            dirs = np.asarray(cam.ray_dirs_cam) @ data.cam_xmat[cam.cam_id].reshape(3, 3).T
            static_key = cast_geoms(
                static_slices, jnp.asarray(data.cam_xpos[cam.cam_id], jnp.float32),
                jnp.asarray(dirs, jnp.float32), jnp.asarray(data.geom_xpos[ids], jnp.float32),
                jnp.asarray(data.geom_xmat[ids].reshape(-1, 3, 3), jnp.float32),
                jnp.asarray(mj_model.geom_size[ids], jnp.float32), _index_bits(ids.size))
        tiles, tile_k = None, ()
        ts = int(np.gcd(np.gcd(cam.height, cam.width), tile)) if tile > 0 else 0
        if ts > 1:
            tiles = Tiles.create(cam, ts, obb_half_extents(mj_model, ids))
            tile_k = tuple(min(b - a, int(max_per_tile)) for _, a, b in cast_slices)
        l = np.asarray(light_dir, np.float64)
        return RGBDCamera(
            camera=cam,
            geom_ids=jnp.asarray(ids, jnp.int32),
            geom_types=jnp.asarray(gtype, jnp.int32),
            geom_sizes=jnp.asarray(mj_model.geom_size[ids], jnp.float32),
            default_rgba=jnp.asarray(rgba, jnp.float32),
            light_dir=jnp.asarray(l / np.linalg.norm(l), jnp.float32),
            background=jnp.asarray(background, jnp.float32),
            static_key=static_key, tiles=tiles, tile_k=tile_k,
            type_slices=tuple(cast_slices), all_slices=tuple(all_slices),
            far=float(far), ambient=float(ambient), key=float(key), head=float(head),
            skipped_geoms=skipped, culled_geoms=culled, supersample=supersample,
        )

    # ----------------------------------------------------------------------------------------

    def cast(self, mjx_data, geom_sizes: jax.Array | None = None):
        """Ray-casts all pixels. Returns (t [P] ray distance, inf = miss; k [P] winner index
        into `geom_ids`; origin [3]; dirs [P, 3] world unit directions). Unbatched."""
        sizes = self.geom_sizes if geom_sizes is None else geom_sizes
        origin, dirs = self.camera.world_rays(mjx_data)
        bits = _index_bits(len(self.geom_types))
        use_cache = self.static_key is not None and geom_sizes is None
        slices = self.type_slices if use_cache else self.all_slices
        key = None
        xpos, xmat = mjx_data.geom_xpos[self.geom_ids], mjx_data.geom_xmat[self.geom_ids]
        if slices and self.tiles is not None and use_cache:
            key = cast_geoms_tiled(slices, self.tile_k, self.tiles, origin,
                                   self.camera.pose(mjx_data)[1], xpos, xmat, sizes, bits)
        elif slices:
            key = cast_geoms(slices, origin, dirs, xpos, xmat, sizes, bits)  # [P]
        if use_cache:
            key = self.static_key if key is None else jnp.minimum(key, self.static_key)
        t, k = _unpack(key, bits)
        return t, k, origin, dirs

    def tile_overflow(self, mjx_data) -> jax.Array:
        """int32 scalar: how many geoms the tile culling drops in the worst tile for this state
        (0 = the tiled render is exact). Unbatched; vmap for [B]."""
        if self.tiles is None or not self.type_slices:
            return jnp.int32(0)
        pos, rot = self.camera.pose(mjx_data)
        counts = tile_overlap_counts(self.type_slices, self.tiles, pos, rot,
                                     mjx_data.geom_xpos[self.geom_ids],
                                     mjx_data.geom_xmat[self.geom_ids])
        ks = jnp.asarray(self.tile_k, jnp.int32)[:, None]
        return jnp.max(jnp.maximum(counts - ks, 0))

    def shade(self, mjx_data, t, k, origin, dirs, geom_rgba=None, geom_sizes=None):
        """Turns a cast (see `cast`) into (rgb uint8 [H, W, 3], depth float32 [H, W]), averaging each
        pixel's `supersample` x `supersample` rays."""
        sizes = self.geom_sizes if geom_sizes is None else geom_sizes
        h, w = self.camera.height, self.camera.width
        depth = t * self.camera.axis_cos
        hit = depth < self.far  # inf (miss) fails too
        depth = jnp.where(hit, depth, self.far)
        # one row gather per pixel from a per-env [G, 16] table (cheaper than 5 separate gathers)
        rgba = self.default_rgba if geom_rgba is None else geom_rgba
        ids = self.geom_ids
        table = jnp.concatenate([mjx_data.geom_xpos[ids], mjx_data.geom_xmat[ids].reshape(-1, 9),
                                 sizes, self.geom_types[:, None].astype(sizes.dtype)], axis=-1)
        row = jnp.take(table, k, axis=0, mode="clip")  # [P, 16]
        # from here on struct-of-arrays ([P] components): no reductions over a trailing 3-axis
        r = [row[:, i] for i in range(16)]
        xmat = lambda i, j: r[3 + 3 * i + j]  # world-from-local rotation entry (i, j)
        dx, dy, dz = dirs[:, 0], dirs[:, 1], dirs[:, 2]
        tt = jnp.where(hit, t, 0.0)
        rel = [origin[i] + tt * dirs[:, i] - r[i] for i in range(3)]
        p_local = tuple(xmat(0, j) * rel[0] + xmat(1, j) * rel[1] + xmat(2, j) * rel[2]
                        for j in range(3))  # R^T rel
        nl = _local_normal(r[15].astype(jnp.int32), p_local, (r[12], r[13], r[14]))
        n = [xmat(i, 0) * nl[0] + xmat(i, 1) * nl[1] + xmat(i, 2) * nl[2] for i in range(3)]
        inv = jax.lax.rsqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2] + _EPS)
        n = [c * inv for c in n]
        n_dot_ray = n[0] * dx + n[1] * dy + n[2] * dz
        # two-sided: flip normals that face away from the camera
        n = [jnp.where(n_dot_ray > 0, -c, c) for c in n]
        light = self.light_dir
        lam = (self.ambient + self.key * jnp.maximum(n[0] * light[0] + n[1] * light[1]
                                                     + n[2] * light[2], 0.0)
               + self.head * jnp.abs(n_dot_ray))
        # without the barrier XLA fuses the whole shading chain into the [P, 3] colour output
        # and recomputes it once per channel (measured 2.4x slower on CPU)
        lam = jax.lax.optimization_barrier(lam)
        colour = jnp.take(rgba[ids, :3], k, axis=0, mode="clip")
        col = jnp.clip(jnp.where(hit[:, None], colour * lam[:, None], self.background[None, :]), 0.0, 1.0)
        col, depth = col.reshape(h, w, 3), depth.reshape(h, w)
        s = self.supersample
        if s > 1:  # box filter: each output pixel is the mean of its s x s rays
            col = col.reshape(h // s, s, w // s, s, 3).mean(axis=(1, 3))
            depth = depth.reshape(h // s, s, w // s, s).mean(axis=(1, 3))
        rgb = jnp.round(col * 255.0).astype(jnp.uint8)
        return rgb, depth.astype(jnp.float32)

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
