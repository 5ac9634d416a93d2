"""Video-prediction metrics for plans: SSIM and PSNR on RGB (dm-pix), depth RMSE in metres.

Inputs are batches of frames with a sub-goal axis: rgb uint8 [N, K, H, W, 3], depth metres
[N, K, H, W]. Every metric is returned per sub-goal k (mean over the N clips), shape [K].
SSIM is dm-pix's Gaussian-window SSIM (11 x 11, sigma 1.5, k1 0.01, k2 0.03, the standard
parameters) on RGB in [0, 1]; PSNR is 10 log10(1 / MSE) on RGB in [0, 1], per frame, then averaged.
LPIPS / FID / FVD need pretrained networks that cannot be obtained offline and are not computed.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def _check(pred, target, name: str, ndim: int) -> None:
    if pred.shape != target.shape or pred.ndim != ndim:
        raise ValueError(f"{name}: prediction {tuple(pred.shape)} and target {tuple(target.shape)} must be equal "
                         f"{ndim}-D arrays")


@jax.jit
def _ssim_psnr(pred, target):
    import dm_pix

    lead = pred.shape[:-3]
    flat = lambda x: x.reshape((-1,) + x.shape[-3:])  # dm-pix takes [B, H, W, C]
    ssim = dm_pix.ssim(flat(pred), flat(target), max_val=1.0).reshape(lead)
    mse = jnp.mean((pred - target) ** 2, axis=(-3, -2, -1))
    psnr = 10.0 * jnp.log10(1.0 / jnp.maximum(mse, 1e-10))
    return ssim, psnr


def rgb_metrics(pred_rgb: np.ndarray, target_rgb: np.ndarray) -> dict:
    """uint8 [N, K, H, W, 3] pairs -> {"ssim": [K], "psnr": [K]} (means over N)."""
    _check(pred_rgb, target_rgb, "rgb", 5)
    p = jnp.asarray(pred_rgb, jnp.float32) / 255.0
    t = jnp.asarray(target_rgb, jnp.float32) / 255.0
    ssim, psnr = _ssim_psnr(p, t)
    return {"ssim": np.asarray(ssim).mean(axis=0), "psnr": np.asarray(psnr).mean(axis=0)}


def depth_rmse(pred_depth: np.ndarray, target_depth: np.ndarray) -> np.ndarray:
    """metres [N, K, H, W] pairs -> RMSE per sub-goal [K] (per-frame RMSE averaged over N)."""
    _check(pred_depth, target_depth, "depth", 4)
    err = (np.asarray(pred_depth, np.float64) - np.asarray(target_depth, np.float64)) ** 2
    return np.sqrt(err.mean(axis=(2, 3))).mean(axis=0)


def change_metrics(pred_rgb: np.ndarray, target_rgb: np.ndarray, cond_rgb: np.ndarray,
                   threshold: float = 0.1) -> dict:
    """Whether a plan moves the right pixels: RGB [N, K, H, W, 3] uint8 pairs and the conditioning
    frame [N, H, W, 3] -> per sub-goal [K]:
      motion_pred, motion_true  mean |frame_k - cond| over pixels and channels (RGB in [0, 1]);
                                a planner that copies its conditioning frame has motion_pred 0
      change_iou                IoU of the changed-pixel masks (max over channels of |frame_k - cond|
                                > threshold) of prediction and truth; clips where neither changes
                                count as 1. Copy-frame scores 0 wherever the truth changes.
    """
    _check(pred_rgb, target_rgb, "rgb", 5)
    if cond_rgb.shape != pred_rgb.shape[:1] + pred_rgb.shape[2:]:
        raise ValueError(f"cond_rgb {tuple(cond_rgb.shape)} must be [N, H, W, 3] matching {tuple(pred_rgb.shape)}")
    if not 0.0 < threshold < 1.0:
        raise ValueError(f"threshold must be in (0, 1), got {threshold}")
    f = lambda x: np.asarray(x, np.float32) / 255.0
    p, t, c = f(pred_rgb), f(target_rgb), f(cond_rgb)[:, None]
    dp, dt = np.abs(p - c), np.abs(t - c)
    mp, mt = dp.max(axis=-1) > threshold, dt.max(axis=-1) > threshold
    inter = (mp & mt).sum(axis=(2, 3))
    union = (mp | mt).sum(axis=(2, 3))
    iou = np.where(union > 0, inter / np.maximum(union, 1), 1.0)
    return {"motion_pred": dp.mean(axis=(2, 3, 4)).mean(axis=0), "motion_true": dt.mean(axis=(2, 3, 4)).mean(axis=0),
            "change_iou": iou.mean(axis=0)}
