"""Pinhole camera model built once, in numpy, from a named MuJoCo camera.

MuJoCo camera conventions (used throughout `clover_jax.render`):
    * the camera frame's columns in world coordinates are `cam_xmat` (x right, y up), and the
      camera looks along its own -z axis;
    * `fovy` is the vertical field of view in degrees; pixels are square, so the horizontal
      field of view follows from the aspect ratio W / H;
    * image row 0 is the top of the picture, column 0 its left (as `mujoco.Renderer` returns).

The pose is NOT baked in: `cam_xpos` / `cam_xmat` are read from the mjx `Data` at render time, so
a camera on a moving body works too. What is precomputed are the per-pixel ray directions in the
camera frame and the intrinsics.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct


def camera_names(mj_model: mujoco.MjModel) -> list[str]:
    """Names of all cameras of `mj_model`, in id order (unnamed ones as '<id>')."""
    out = []
    for i in range(mj_model.ncam):
        name = mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, i)
        out.append(name if name else f"<{i}>")
    return out


def resolve_camera(mj_model: mujoco.MjModel, camera: str | int) -> int:
    """Camera id of `camera` (a name, or an int id); a clear ValueError if there is no such camera."""
    available = camera_names(mj_model)
    if isinstance(camera, (int, np.integer)) and not isinstance(camera, bool):
        if 0 <= int(camera) < mj_model.ncam:
            return int(camera)
        raise ValueError(f"camera id {camera} out of range; the model has {mj_model.ncam} "
                         f"camera(s): {available}")
    cam_id = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, str(camera))
    if cam_id < 0:
        raise ValueError(f"unknown camera {camera!r}; available cameras: {available}")
    return cam_id


def pinhole_intrinsics(fovy_deg: float, height: int, width: int) -> np.ndarray:
    """The 3x3 intrinsic matrix K (pixel units, principal point at the image centre).

    f = (H / 2) / tan(fovy / 2) for both axes (square pixels). A camera-frame point (x, y, z),
    z < 0 in front of the camera, projects to column u = cx + f * x / -z and row
    v = cy - f * y / -z (rows grow downwards), with (u, v) continuous pixel coordinates whose
    pixel centres are at integer + 0.5.
    """
    f = 0.5 * height / np.tan(0.5 * np.deg2rad(fovy_deg))
    return np.array([[f, 0.0, 0.5 * width], [0.0, f, 0.5 * height], [0.0, 0.0, 1.0]])


@struct.dataclass
class Camera:
    """A pinhole camera of resolution [H, W] attached to MuJoCo camera `cam_id`.

    Attributes:
        ray_dirs_cam: [H*W, 3] unit ray directions in the camera frame, row-major over pixels
            (pixel (i, j) is entry i * W + j), through the pixel centres.
        axis_cos: [H*W] cosine between each ray and the optical axis (-z): metric depth along the
            axis = ray distance * axis_cos.
        intrinsics: [3, 3] K matrix (see `pinhole_intrinsics`).
        cam_id, height, width, fovy: static metadata.
    """

    ray_dirs_cam: jax.Array
    axis_cos: jax.Array
    intrinsics: jax.Array
    cam_id: int = struct.field(pytree_node=False)
    height: int = struct.field(pytree_node=False)
    width: int = struct.field(pytree_node=False)
    fovy: float = struct.field(pytree_node=False)

    @staticmethod
    def create(mj_model: mujoco.MjModel, camera: str | int, height: int, width: int) -> "Camera":
        """Builds the camera model in numpy. Errors: non-positive resolution, unknown camera."""
        for name, v in (("height", height), ("width", width)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
                raise ValueError(f"camera {name} must be a positive int, got {v!r}")
        cam_id = resolve_camera(mj_model, camera)
        if mj_model.cam_sensorsize[cam_id].any():
            raise NotImplementedError("cameras given by sensorsize/focal (physical intrinsics) are "
                                      "not supported; give the camera a fovy")
        fovy = float(mj_model.cam_fovy[cam_id])
        k = pinhole_intrinsics(fovy, height, width)
        f, cx, cy = k[0, 0], k[0, 2], k[1, 2]
        jj, ii = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
        dirs = np.stack([(jj - cx) / f, -(ii - cy) / f, -np.ones_like(jj)], axis=-1).reshape(-1, 3)
        dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
        return Camera(
            ray_dirs_cam=jnp.asarray(dirs, jnp.float32),
            axis_cos=jnp.asarray(-dirs[:, 2], jnp.float32),
            intrinsics=jnp.asarray(k, jnp.float32),
            cam_id=int(cam_id), height=int(height), width=int(width), fovy=fovy,
        )

    def pose(self, mjx_data) -> tuple[jax.Array, jax.Array]:
        """(position [3], rotation [3, 3] whose columns are the camera axes) from mjx Data."""
        return mjx_data.cam_xpos[self.cam_id], mjx_data.cam_xmat[self.cam_id]

    def world_rays(self, mjx_data) -> tuple[jax.Array, jax.Array]:
        """(origin [3], unit directions [H*W, 3]) of the pixel rays in world coordinates."""
        pos, rot = self.pose(mjx_data)
        d = self.ray_dirs_cam  # elementwise R @ d (a [P,3]x[3,3] dot is slow per env on CPU)
        return pos, d[:, 0:1] * rot[:, 0] + d[:, 1:2] * rot[:, 1] + d[:, 2:3] * rot[:, 2]

    def project(self, points_world: np.ndarray, cam_pos: np.ndarray, cam_mat: np.ndarray) -> np.ndarray:
        """Projects world points [N, 3] to continuous pixel coords [N, 2] as (row, col); numpy.

        Row/col are continuous (pixel (i, j) covers [i, i+1) x [j, j+1)); points behind the
        camera give NaN.
        """
        k = np.asarray(self.intrinsics)
        p = (np.asarray(points_world) - cam_pos) @ np.asarray(cam_mat)  # camera frame
        z = -p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            col = k[0, 2] + k[0, 0] * p[:, 0] / z
            row = k[1, 2] - k[1, 1] * p[:, 1] / z
        bad = z <= 0
        return np.where(bad[:, None], np.nan, np.stack([row, col], axis=-1))
