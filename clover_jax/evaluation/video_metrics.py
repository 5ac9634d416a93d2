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
