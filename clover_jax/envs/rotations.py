"""Rotation helpers in JAX. Euler angles are CALVIN's/PyBullet's xyz convention:
R = Rz(yaw) @ Ry(pitch) @ Rx(roll), euler = (roll, pitch, yaw). Quaternions are (w, x, y, z)."""

import jax.numpy as jnp


def euler_to_mat(euler):
    """[..., 3] euler -> [..., 3, 3] rotation matrix."""
    r, p, y = euler[..., 0], euler[..., 1], euler[..., 2]
    cr, sr, cp, sp, cy, sy = jnp.cos(r), jnp.sin(r), jnp.cos(p), jnp.sin(p), jnp.cos(y), jnp.sin(y)
    row0 = jnp.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1)
    row1 = jnp.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1)
    row2 = jnp.stack([-sp, cp * sr, cp * cr], -1)
    return jnp.stack([row0, row1, row2], -2)


def mat_to_euler(mat):
    """[..., 3, 3] rotation matrix -> [..., 3] euler (roll, pitch, yaw)."""
    sp = jnp.clip(-mat[..., 2, 0], -1.0, 1.0)
    pitch = jnp.arcsin(sp)
    roll = jnp.arctan2(mat[..., 2, 1], mat[..., 2, 2])
    yaw = jnp.arctan2(mat[..., 1, 0], mat[..., 0, 0])
    return jnp.stack([roll, pitch, yaw], -1)


def quat_to_mat(q):
    """[..., 4] unit quaternion (w, x, y, z) -> [..., 3, 3]."""
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def quat_to_euler(q):
    """[..., 4] quaternion -> [..., 3] euler."""
    return mat_to_euler(quat_to_mat(q))


def wrap_angle(a):
    """Angles wrapped to (-pi, pi]."""
    return jnp.arctan2(jnp.sin(a), jnp.cos(a))
