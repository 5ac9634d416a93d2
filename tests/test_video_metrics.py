"""Plan metrics: dm-pix SSIM checked against a direct implementation of the SSIM formula, PSNR and
depth RMSE on hand examples, and the planner evaluation's scoring on a tiny case."""
import numpy as np
import pytest
from scipy.ndimage import correlate1d

from clover_jax.evaluation.video_metrics import depth_rmse, rgb_metrics


def _reference_ssim(a, b, max_val=1.0, size=11, sigma=1.5, k1=0.01, k2=0.03):
    """SSIM of Wang et al. (2004): Gaussian-weighted local moments, 'valid' windows, per channel, mean."""
    x = np.arange(size) - (size - 1) / 2
    g = np.exp(-0.5 * (x / sigma) ** 2)
    g /= g.sum()

    def blur(img):
        out = correlate1d(correlate1d(img, g, axis=0, mode="constant"), g, axis=1, mode="constant")
        r = size // 2
        return out[r:-r, r:-r]

    c1, c2 = (k1 * max_val) ** 2, (k2 * max_val) ** 2
    vals = []
    for c in range(a.shape[-1]):
        u, v = a[..., c].astype(np.float64), b[..., c].astype(np.float64)
        mu_u, mu_v = blur(u), blur(v)
        s_uu, s_vv, s_uv = blur(u * u) - mu_u ** 2, blur(v * v) - mu_v ** 2, blur(u * v) - mu_u * mu_v
        vals.append(((2 * mu_u * mu_v + c1) * (2 * s_uv + c2)) / ((mu_u ** 2 + mu_v ** 2 + c1) * (s_uu + s_vv + c2)))
    return float(np.mean(vals))


def test_ssim_matches_reference_formula():
    r = np.random.default_rng(0)
    a = r.integers(0, 256, (2, 3, 32, 32, 3)).astype(np.uint8)
    noise = r.integers(-40, 40, a.shape)
    b = np.clip(a.astype(int) + noise, 0, 255).astype(np.uint8)
    got = rgb_metrics(b, a)["ssim"]
    ref = np.mean([[_reference_ssim(b[n, k] / 255.0, a[n, k] / 255.0) for k in range(3)] for n in range(2)], axis=0)
    np.testing.assert_allclose(got, ref, atol=1e-4)
    np.testing.assert_allclose(rgb_metrics(a, a)["ssim"], 1.0, atol=1e-6)


def test_psnr_and_depth_rmse_hand_examples():
    a = np.zeros((1, 2, 8, 8, 3), np.uint8)
    b = a.copy()
    b[:, 0] = 51  # error 0.2 everywhere -> MSE 0.04 -> 13.979 dB
    b[:, 1] = 255  # error 1.0 -> 0 dB
    np.testing.assert_allclose(rgb_metrics(b, a)["psnr"], [10 * np.log10(1 / 0.04), 0.0], atol=1e-3)
    d = np.ones((2, 2, 4, 4), np.float32)
    e = d.copy()
    e[:, 1] += 0.1
    e[0, 0, 0, 0] += 0.4  # one pixel of 16 off by 0.4 in clip 0 only -> sqrt(0.16/16) = 0.1, mean over N 0.05
    np.testing.assert_allclose(depth_rmse(e, d), [0.05, 0.1], atol=1e-6)
    with pytest.raises(ValueError, match="must be equal"):
        depth_rmse(e[:, :1], d)


def test_score_prefers_the_true_frames_over_a_copy():
    from experiments.eval_planner import score

    r = np.random.default_rng(1)
    true_rgb = r.integers(0, 256, (2, 3, 16, 16, 3)).astype(np.uint8)
    true_d = r.uniform(0.8, 1.8, (2, 3, 16, 16)).astype(np.float32)
    perfect = score(true_rgb, true_d, true_rgb, true_d)
    copy = score(np.repeat(true_rgb[:, :1], 3, 1), np.repeat(true_d[:, :1], 3, 1), true_rgb, true_d)
    assert perfect["depth_rmse_m"] == [0.0, 0.0, 0.0] and copy["depth_rmse_m"][0] == 0.0
    assert all(p > c for p, c in zip(perfect["ssim"][1:], copy["ssim"][1:]))
    assert all(c > 0 for c in copy["depth_rmse_m"][1:])


def test_change_metrics_hand_example():
    from clover_jax.evaluation.video_metrics import change_metrics

    cond = np.zeros((1, 4, 4, 3), np.uint8)
    true = np.zeros((1, 2, 4, 4, 3), np.uint8)
    true[0, :, 0, :2] = 255  # truth: two pixels change at both k
    pred = np.zeros_like(true)
    pred[0, 0, 0, :2] = 255  # k=0 exact
    pred[0, 1, 0, 1:3] = 255  # k=1 one of three pixels shared -> IoU 1/3
    m = change_metrics(pred, true, cond)
    np.testing.assert_allclose(m["change_iou"], [1.0, 1 / 3], atol=1e-6)
    np.testing.assert_allclose(m["motion_true"], [2 / 16, 2 / 16], atol=1e-6)
    copy = change_metrics(np.repeat(cond[:, None], 2, 1), true, cond)
    np.testing.assert_allclose(copy["change_iou"], [0.0, 0.0])
    np.testing.assert_allclose(copy["motion_pred"], [0.0, 0.0])
    still = change_metrics(np.repeat(cond[:, None], 2, 1), np.repeat(cond[:, None], 2, 1), cond)
    np.testing.assert_allclose(still["change_iou"], [1.0, 1.0])  # nothing moves, nothing predicted
    with pytest.raises(ValueError, match="cond_rgb"):
        change_metrics(pred, true, cond[:, :2])


def test_reconstruction_errors_hand_example():
    """eval_planner --reconstruction: a sampler that returns its (true) init plus the conditioning
    frame scores 0 everywhere; one that returns the conditioning frame (drops the change) misses
    each moving pixel by its change and no static one; the sampler gets every (s, steps) setting."""
    from experiments.eval_planner import RECONSTRUCTION_SETTINGS, reconstruction_errors

    cond = np.zeros((1, 2, 2, 4), np.float32)
    truth = np.zeros((1, 1, 2, 2, 4), np.float32)
    truth[0, 0, 0, 0, 1] = 0.5  # one moving pixel (change 0.5 > 0.2), one barely changed (0.1), two static
    truth[0, 0, 1, 1, 2] = 0.1
    seen = []

    def exact(init, strength, steps):
        seen.append((strength, steps))
        return cond[:, None] + init

    got = reconstruction_errors(exact, cond, truth)
    assert seen == list(RECONSTRUCTION_SETTINGS) and len(got) == len(RECONSTRUCTION_SETTINGS)
    assert all(v == {"moving": 0.0, "static": 0.0} for v in got.values())
    dropped = reconstruction_errors(lambda init, s, n: np.repeat(cond[:, None], 1, 1), cond, truth)
    for v in dropped.values():
        assert v["moving"] == 0.5 and abs(v["static"] - 0.1 / 3) < 1e-5


def test_action_agreement_is_one_for_the_true_goal_and_lower_for_another():
    import jax

    from clover_jax.configs.policy import get_config
    from clover_jax.models.policy import build_policy
    from experiments.eval_planner import action_agreement

    cfg = get_config("tiny")
    policy = build_policy(cfg)
    params = policy.init(jax.random.PRNGKey(0))
    s = cfg.model.image_size
    r = np.random.default_rng(0)
    rgb = lambda n: r.integers(0, 256, (n, s, s, 3)).astype(np.uint8)
    dep = lambda n: r.uniform(0.5, 1.5, (n, s, s)).astype(np.float32)
    norm = {"depth_mean": 1.0, "depth_std": 0.3}
    cr, cd, tr, td = rgb(6), dep(6), rgb(6), dep(6)
    # a 2-frame plan whose frame 1 is the truth and frame 2 another image
    other_rgb, other_d = rgb(6), dep(6)
    plan_rgb, plan_d = np.stack([tr, other_rgb], 1), np.stack([td, other_d], 1)
    same = action_agreement(policy, params, norm, cr, cd, plan_rgb, plan_d, tr, td)
    assert same["action_cosine_k1"] == pytest.approx(1.0, abs=1e-5) and same["gripper_agree_k1"] == 1.0
    assert same["action_cosine_by_goal"][0] == same["action_cosine_k1"]
    assert same["action_cosine_by_goal"][1] < 0.999
    swapped = action_agreement(policy, params, norm, cr, cd, plan_rgb[:, ::-1], plan_d[:, ::-1], tr, td)
    assert swapped["action_cosine_k1"] == pytest.approx(same["action_cosine_by_goal"][1], abs=1e-5)
    assert swapped["action_cosine_by_goal"][1] == pytest.approx(1.0, abs=1e-5)


def test_retrieval_phase_groups_hand_example():
    """experiments.retrieval_phase: clips grouped by where they start in their segment."""
    from experiments.retrieval_phase import PHASES, phase_rows

    offset = np.array([0, 5, 20, 29, 30, 45, 95, 0])
    seg_len = np.array([100, 100, 100, 100, 100, 100, 100, 8])
    g = phase_rows(offset, seg_len)
    assert tuple(g) == PHASES
    np.testing.assert_array_equal(g["start"], [0, 7])
    np.testing.assert_array_equal(g["20-29"], [2, 3])
    np.testing.assert_array_equal(g["40-49"], [5])
    np.testing.assert_array_equal(g["last 10"], [6, 7])  # a short segment's start is also in its last 10
