"""Batched ray-cast RGB-D camera in pure JAX (works under vmap / lax.scan on any backend).

    from clover_jax.render import RGBDCamera
    cam = RGBDCamera.create(mj_model, camera="static", height=64, width=64)
    rgb, depth = cam.render(mjx_model, mjx_data)          # [H, W, 3] uint8, [H, W] float32
"""

from clover_jax.render.camera import Camera, camera_names, pinhole_intrinsics, resolve_camera
from clover_jax.render.raycast import RGBDCamera, Tiles, effective_rgba, render_batch

__all__ = ["Camera", "RGBDCamera", "Tiles", "camera_names", "effective_rgba", "pinhole_intrinsics",
           "render_batch", "resolve_camera"]
