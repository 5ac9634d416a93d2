"""Pictures of plans: sample grids (PNG) and animated plans (GIF), numpy/PIL only.

All images are uint8 [H, W, 3]; depth is shown as grey, near bright, over a fixed metric range.
"""
from __future__ import annotations

import os

import numpy as np


def depth_to_rgb(depth: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """depth metres [..., H, W] -> uint8 [..., H, W, 3] grey, near = bright, over [lo, hi]."""
    g = 1.0 - np.clip((np.asarray(depth, np.float32) - lo) / max(hi - lo, 1e-6), 0.0, 1.0)
    return np.repeat((g * 230 + 25).astype(np.uint8)[..., None], 3, axis=-1)


def _zoom(img: np.ndarray, zoom: int) -> np.ndarray:
    return np.repeat(np.repeat(img, zoom, -3), zoom, -2) if zoom > 1 else img


def _row(images, gap: int = 2) -> np.ndarray:
    h = images[0].shape[0]
    out = []
    for i, im in enumerate(images):
        if i:
            out.append(np.full((h, gap, 3), 255, np.uint8))
        out.append(im)
    return np.concatenate(out, axis=1)


def _column(rows, gap: int = 2) -> np.ndarray:
    w = max(r.shape[1] for r in rows)
    out = []
    for i, r in enumerate(rows):
        if i:
            out.append(np.full((gap, w, 3), 255, np.uint8))
        out.append(np.pad(r, ((0, 0), (0, w - r.shape[1]), (0, 0)), constant_values=255))
    return np.concatenate(out, axis=0)


def plan_grid(cond_rgb, cond_depth, gen_rgb, gen_depth, gt_rgb=None, gt_depth=None, *, depth_range, zoom: int = 2):
    """One PNG-able grid for N examples.

    cond_rgb uint8 [N, H, W, 3], cond_depth [N, H, W]; gen_* [N, K, H, W(, 3)]; gt_* optional, same.
    Per example, rows: generated RGB, ground-truth RGB, generated depth, ground-truth depth, each
    starting with the conditioning frame."""
    lo, hi = depth_range
    rows = []
    for n in range(len(cond_rgb)):
        c_rgb, c_d = cond_rgb[n], depth_to_rgb(cond_depth[n], lo, hi)
        rows.append(_row([c_rgb] + list(gen_rgb[n])))
        if gt_rgb is not None:
            rows.append(_row([c_rgb] + list(gt_rgb[n])))
        rows.append(_row([c_d] + list(depth_to_rgb(gen_depth[n], lo, hi))))
        if gt_depth is not None:
            rows.append(_row([c_d] + list(depth_to_rgb(gt_depth[n], lo, hi))))
        rows.append(np.full((4, rows[-1].shape[1], 3), 255, np.uint8))
    return _zoom(_column(rows), zoom)


def plan_animation(cond_rgb, cond_depth, gen_rgb, gen_depth, gt_rgb=None, gt_depth=None, *, depth_range,
                   zoom: int = 3) -> list[np.ndarray]:
    """Frames of a GIF for one example: at frame k, [generated RGB | generated depth (| GT RGB | GT depth)];
    frame 0 shows the conditioning frame. Inputs as in plan_grid without the N axis."""
    lo, hi = depth_range
    frames = []
    for k in range(len(gen_rgb) + 1):
        pick = (lambda seq, c: c if k == 0 else seq[k - 1])
        parts = [pick(gen_rgb, cond_rgb), depth_to_rgb(pick(gen_depth, cond_depth), lo, hi)]
        if gt_rgb is not None:
            parts += [pick(gt_rgb, cond_rgb), depth_to_rgb(pick(gt_depth, cond_depth), lo, hi)]
        frames.append(_zoom(_row(parts), zoom))
    return frames


def save_png(path: str, image: np.ndarray) -> None:
    from PIL import Image

    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    Image.fromarray(image).save(path)


def save_gif(path: str, frames: list[np.ndarray], fps: float = 4.0) -> None:
    import imageio.v2 as imageio

    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    imageio.mimsave(path, frames, duration=1.0 / fps, loop=0)
