"""How well do state embeddings measure the distance to a goal? (paper Fig. 3 / Fig. 9)

    python -m experiments.embedding_distance --idm runs/policy --bc runs/policy_bc \
        --data data/clover_rlds/1.0.0 --split validation --out outputs/embedding_distance

Protocol. Task segments of the validation split on scene D are sampled (--num_segments, seed
--seed); in each, --anchors_per_segment anchor frames t; for every goal offset k in --offsets
with g = t + k inside the segment, one *curve*: the cosine distance D(t', g) = 1 - cos(e(t'), e(g))
of every frame t' in [t, g] to the ground-truth goal frame g, as a function of the steps to the
goal s = g - t' (k, ..., 0). Embeddings compared:

  idm           the trained feedback (IDM) policy: e(t') with the "cur" query, e(g) with the "goal"
                query, i.e. exactly the two embeddings whose difference the action heads read.
                This is the headline variant. It need not reach 0 at s = 0 (the two queries
                differ), which is why the same-query variants are reported too:
  idm_goal_goal the IDM with the "goal" query on both sides (how sub-goals are compared with
                each other for replanning, SPEC section 3); 0 at s = 0 by construction
  idm_cur_cur   the IDM with the "cur" query on both sides; 0 at s = 0 by construction
  raw_pixels    the normalised RGB-D frame flattened (RGB in [-1, 1], depth clipped at 2 m, then
                (d - mean) / std):
                the "no learned metric" baseline
  bc            the behaviour-cloning baseline's embedding ("cur" query, its only one)

Frames are normalised exactly as the policy saw them in training
(clover_jax.data.loaders.normalize_policy_frames, the PolicyPairLoader normalisation) with the
depth statistics stored in each checkpoint (fallback: the dataset's train-split statistics);
raw pixels use the IDM checkpoint's statistics.

Monotonicity per curve: Spearman rank correlation rho between steps-to-goal and distance
(+1: the distance falls strictly as the goal comes closer). Reported per embedding: mean and
median rho over curves, the fraction of curves with rho > 0.8, the mean distance at the start
of the curves (s = k) and at the goal (s = 0), all also per offset k. A curve whose distances are
all equal has no rho (counted in n_undefined, and not as rho > 0.8).

Outputs in --out: embedding_distance.png (panels (a) IDM, (b) raw pixels, (c) BC: mean curve per
offset and a few individual curves), embedding_distance_idm_queries.png (the IDM query
variants), embedding_distance.json (the figures and the run's settings), curves.npz (every
distance), and a table on stdout.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import numpy as np

from clover_jax.envs import scene as scene_lib
from clover_jax.data.loaders import FrameTable, _norm_stats, normalize_policy_frames, policy_depth_norm
from clover_jax.data.rlds_format import DatasetFormatError, open_split
from clover_jax.training.checkpoint import CheckpointMismatchError, load_model_from_checkpoint, resolve_checkpoint_dir

DEFAULT_OFFSETS = (5, 10, 15, 20)
RHO_THRESHOLD = 0.8

# name -> (short title, which embedding, query of t', query of g)
EMBEDDINGS = {
    "idm": ("IDM state embedding (cur -> goal query)", "idm", "cur", "goal"),
    "idm_goal_goal": ("IDM, goal query both sides", "idm", "goal", "goal"),
    "idm_cur_cur": ("IDM, cur query both sides", "idm", "cur", "cur"),
    "raw_pixels": ("raw pixels (normalised RGB-D)", "raw", None, None),
    "bc": ("BC policy embedding (cur query)", "bc", "cur", "cur"),
}
MAIN_PANELS = ("idm", "raw_pixels", "bc")
IDM_PANELS = ("idm", "idm_goal_goal", "idm_cur_cur")


# ----------------------------------------------------------------------------------------------
# statistics

def rankdata(x) -> np.ndarray:
    """Ranks 1..n of a 1-D array, ties get the average of their ranks (scipy's 'average')."""
    x = np.asarray(x, dtype=np.float64).ravel()
    n = len(x)
    order = np.argsort(x, kind="mergesort")
    xs = x[order]
    new = np.empty(n, bool)
    if n:
        new[0] = True
        new[1:] = xs[1:] != xs[:-1]
    starts = np.flatnonzero(new)
    ends = np.r_[starts[1:], n]
    avg = (starts + ends - 1) / 2.0 + 1.0
    ranks = np.empty(n, np.float64)
    ranks[order] = avg[np.cumsum(new) - 1]
    return ranks


def spearman(x, y) -> float:
    """Spearman rank correlation of two equally long 1-D sequences (Pearson of the average ranks).

    NaN when either sequence is constant (or shorter than 2)."""
    x, y = np.asarray(x).ravel(), np.asarray(y).ravel()
    if x.shape != y.shape:
        raise ValueError(f"spearman: x and y differ in length ({x.size} vs {y.size})")
    if x.size < 2:
        return float("nan")
    rx, ry = rankdata(x), rankdata(y)
    rx -= rx.mean()
    ry -= ry.mean()
    den = math.sqrt(float(np.sum(rx * rx)) * float(np.sum(ry * ry)))
    if den == 0.0:
        return float("nan")
    return float(np.clip(np.sum(rx * ry) / den, -1.0, 1.0))


def cosine_distance_np(a: np.ndarray, b: np.ndarray, eps: float = 1e-8, members: int = 1) -> np.ndarray:
    """1 - cos(a, b) along the last axis in float64 (same definition as models.policy.cosine_distance).
    members N > 1: a, b are an IDM ensemble's embeddings [..., N*E]; the mean of the N members'
    distances (as `PolicyEnsemble.distance`)."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    if members > 1:
        split = lambda x: x.reshape(x.shape[:-1] + (members, x.shape[-1] // members))
        return np.mean(cosine_distance_np(split(a), split(b), eps), axis=-1)
    num = np.sum(a * b, axis=-1)
    den = np.sqrt(np.sum(a * a, axis=-1) * np.sum(b * b, axis=-1))
    return 1.0 - num / np.maximum(den, eps)


def raw_pixel_vectors(rgb: np.ndarray, depth: np.ndarray, norm: dict) -> np.ndarray:
    """rgb uint8 [N,H,W,3], depth metres [N,H,W] -> normalised RGB-D flattened, float32 [N, H*W*4]
    (`norm`: loaders.policy_depth_norm output)."""
    r, d = normalize_policy_frames(rgb, depth, norm)
    return np.concatenate([r, d], axis=-1).reshape(r.shape[0], -1)


# ----------------------------------------------------------------------------------------------
# sampling

def segment_episodes(table: FrameTable) -> np.ndarray:
    """Episode index of every segment [G]. Exact without decoding when every episode holds one
    segment or the split has one scene (then only the scene matters); otherwise episode lengths are
    read from the split's episode metadata."""
    G, E = len(table.seg_start), len(table.episode_ids)
    if G == E:
        return np.arange(G)
    if len(set(table.episode_scene)) <= 1:
        return np.zeros(G, np.int64)  # the scene is all a caller asks about; indices are not exact
    source, _ = open_split(table.path, table.split, height=table.height, width=table.width)
    lengths = np.array([int(source[i]["episode_metadata"]["num_steps"]) for i in range(len(source))])
    ep_start = np.r_[0, np.cumsum(lengths)[:-1]]
    return np.searchsorted(ep_start, table.seg_start, side="right") - 1


def sample_curves(table: FrameTable, *, scene: str | None, offsets, num_segments: int, anchors_per_segment: int,
                  seed: int) -> list[dict]:
    """Curves [{segment, anchor t, offset k, goal g}], sorted; see the module docstring.

    Anchors of a segment [s, e) are drawn from [s, e - 1 - max(offsets)] (every offset fits) or,
    in a segment too short for that, from [s, e - 1 - min(offsets)] (the offsets that fit)."""
    offsets = sorted(int(k) for k in offsets)
    if not offsets or offsets[0] < 1:
        raise ValueError(f"offsets must be positive integers, got {offsets}")
    length = table.seg_end - table.seg_start
    eligible = length >= offsets[0] + 1
    if scene:
        scenes = np.asarray(table.episode_scene)[segment_episodes(table)]
        if not np.any(scenes == scene):
            raise DatasetFormatError(f"split {table.split!r} of {table.path!r} has no episode on scene {scene!r} "
                                     f"(scenes present: {sorted(set(table.episode_scene))})")
        eligible &= scenes == scene
    segs = np.flatnonzero(eligible)
    if len(segs) == 0:
        raise DatasetFormatError(f"split {table.split!r} of {table.path!r}: no task segment on scene {scene!r} "
                                 f"has the {offsets[0] + 1} frames the smallest offset needs (longest: "
                                 f"{int(length.max())} frames)")
    rng = np.random.default_rng(seed)
    if num_segments and num_segments < len(segs):
        segs = np.sort(rng.choice(segs, size=num_segments, replace=False))
    curves = []
    for g in segs:
        s, e = int(table.seg_start[g]), int(table.seg_end[g])
        hi = e - 1 - offsets[-1] if e - 1 - offsets[-1] >= s else e - 1 - offsets[0]
        n_anchor = min(anchors_per_segment, hi - s + 1)
        anchors = np.sort(rng.choice(np.arange(s, hi + 1), size=n_anchor, replace=False))
        for t in anchors:
            for k in offsets:
                if t + k <= e - 1:
                    curves.append({"segment": int(g), "anchor": int(t), "offset": int(k), "goal": int(t + k)})
    return curves


# ----------------------------------------------------------------------------------------------
# models

def load_policy(path: str, kind: str, flag: str, use_ema: bool = True):
    """(policy, params, meta, checkpoint dir) of a checkpoint that must hold a `kind` policy."""
    d = resolve_checkpoint_dir(path, flag)
    policy, params, meta = load_model_from_checkpoint(d, use_ema=use_ema)
    got = getattr(policy, "kind", None)
    if got != kind:
        raise CheckpointMismatchError(f"{flag} {d}: holds a policy of kind {got!r}, expected kind {kind!r}")
    return policy, params, meta, d


def depth_normalisation(meta: dict, table: FrameTable) -> dict:
    """The depth normalisation (loaders.policy_depth_norm) the checkpoint was trained with (its
    dataset_stats), else the dataset's train-split statistics; plus where it came from."""
    st = meta.get("dataset_stats") or {}
    if "depth_mean" in st and "depth_std" in st:
        return {**policy_depth_norm(st), "source": f"checkpoint ({st.get('source', '?')})"}
    st = _norm_stats(table, None, "train")
    return {**policy_depth_norm(st), "source": f"dataset {st.get('split', '?')} split"}


def embed_frames(policy, params, table: FrameTable, frames: np.ndarray, queries, norm: dict, *,
                 batch_size: int = 256, desc: str = "embed", progress: bool = True) -> dict:
    """Embeddings {query: float32 [len(frames), E]} of table frames `frames` (global indices).

    One jitted function (all queries per call) over fixed-size batches; the last batch is padded by
    repeating its last frame, so there is a single compile."""
    import jax

    queries = tuple(queries)

    @jax.jit
    def fn(p, rgb, depth):
        return {q: policy.embed(p, rgb, depth, q) for q in queries}

    n = len(frames)
    bs = max(1, min(int(batch_size), n))
    outs = []
    starts = range(0, n, bs)
    if progress:
        from tqdm import tqdm

        starts = tqdm(starts, desc=desc, unit="batch", total=math.ceil(n / bs), file=sys.stderr)
    for i in starts:
        idx = frames[i:i + bs]
        pad = bs - len(idx)
        if pad:
            idx = np.r_[idx, np.full(pad, idx[-1])]
        rgb, dep = normalize_policy_frames(table.rgb[idx], table.depth[idx], norm)
        outs.append((fn(params, rgb, dep), bs - pad))  # dispatch is async; gathered below
    res = {q: [] for q in queries}
    for out, keep in outs:
        for q in queries:
            res[q].append(np.asarray(out[q][:keep], np.float32))
    return {q: np.concatenate(v) for q, v in res.items()}


# ----------------------------------------------------------------------------------------------
# analysis

def curve_distances(curves: list[dict], frames: np.ndarray, emb_cur: np.ndarray, emb_goal: np.ndarray,
                    members: int = 1) -> list:
    """D(t', g) for t' = t..g of each curve (arrays of length k + 1, index j = t' - t); members:
    the ensemble size of the policy that made the embeddings (cosine_distance_np)."""
    out = []
    for c in curves:
        rows = np.searchsorted(frames, np.arange(c["anchor"], c["goal"] + 1))
        g_row = np.searchsorted(frames, c["goal"])
        out.append(cosine_distance_np(emb_cur[rows], emb_goal[g_row][None], members=members))
    return out


def raw_curve_distances(curves: list[dict], table: FrameTable, norm: dict, progress: bool = True) -> list:
    """Raw-pixel D(t', g) per curve (frames normalised on the fly; no [N, H*W*4] matrix is kept)."""
    it = curves
    if progress:
        from tqdm import tqdm

        it = tqdm(curves, desc="raw pixels", unit="curve", file=sys.stderr)
    out = []
    for c in it:
        idx = np.arange(c["anchor"], c["goal"] + 1)
        x = raw_pixel_vectors(table.rgb[idx], table.depth[idx], norm)
        out.append(cosine_distance_np(x, x[-1][None]))
    return out


def _finite(v):
    return None if v is None or not np.isfinite(v) else float(v)


def _dist_at(dists: list, sel, k: int) -> dict | None:
    """Mean / median distance s = k steps before the goal over the curves of `sel` that reach back that far,
    and the share below the paper's D_S = 0.02."""
    d = np.array([dists[i][-1 - k] for i in sel if len(dists[i]) > k])
    if not d.size:
        return None
    return {"mean": float(np.mean(d)), "median": float(np.median(d)), "below_0.02": float(np.mean(d < 0.02)), "n": int(d.size)}


def summarize(curves: list[dict], dists: list) -> dict:
    """Monotonicity and range figures of one embedding (see the module docstring)."""
    def block(sel):
        rho = np.array([spearman(np.arange(len(dists[i]))[::-1], dists[i]) for i in sel])
        ok = np.isfinite(rho)
        start = np.array([dists[i][0] for i in sel])
        goal = np.array([dists[i][-1] for i in sel])
        return {
            "n_curves": int(len(sel)), "n_undefined": int(np.sum(~ok)),
            "spearman_mean": _finite(np.mean(rho[ok])) if ok.any() else None,
            "spearman_median": _finite(np.median(rho[ok])) if ok.any() else None,
            "frac_rho_gt_0.8": float(np.mean(np.where(ok, rho, -np.inf) > RHO_THRESHOLD)),
            "dist_at_start_mean": _finite(np.mean(start)), "dist_at_goal_mean": _finite(np.mean(goal)),
            "dist_range_mean": _finite(np.mean(start) - np.mean(goal)),
            "dist_max": _finite(max(float(np.max(d)) for d in (dists[i] for i in sel))),
            # D at s = 0..3 steps from the goal (curves long enough), and how often D_S = 0.02 fires there
            "dist_at_steps": {str(k): _dist_at(dists, sel, k) for k in range(4)},
        }, rho

    allsel = list(range(len(curves)))
    summary, rho = block(allsel)
    summary["per_offset"] = {}
    for k in sorted({c["offset"] for c in curves}):
        summary["per_offset"][str(k)] = block([i for i, c in enumerate(curves) if c["offset"] == k])[0]
    summary["rho"] = rho
    return summary


def plot(path: str, names, curves: list[dict], dists: dict, summaries: dict, *, examples: int = 4, seed: int = 0,
         title: str = "") -> None:
    """One panel per embedding: distance vs steps-to-goal, mean per offset (bold) and a few
    individual curves of the largest offset (thin)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as e:  # matplotlib is a dev dependency
        raise ImportError("plotting needs matplotlib: pip install -e '.[dev]' (or pip install matplotlib)") from e
    offsets = sorted({c["offset"] for c in curves})
    cmap = plt.get_cmap("viridis")
    colours = {k: cmap(0.15 + 0.7 * i / max(1, len(offsets) - 1)) for i, k in enumerate(offsets)}
    rng = np.random.default_rng(seed)
    kmax = offsets[-1]
    pool = [i for i, c in enumerate(curves) if c["offset"] == kmax]
    ex = list(rng.choice(pool, size=min(examples, len(pool)), replace=False)) if pool else []
    fig, axes = plt.subplots(1, len(names), figsize=(4.6 * len(names), 3.8), squeeze=False)
    for ax, name, letter in zip(axes[0], names, "abcdefgh"):
        d = dists[name]
        for i in ex:
            s = np.arange(len(d[i]))[::-1]
            ax.plot(s, d[i], color="0.6", lw=0.8, alpha=0.8)
        for k in offsets:
            sel = [i for i, c in enumerate(curves) if c["offset"] == k]
            m = np.stack([d[i] for i in sel])
            s = np.arange(k + 1)[::-1]
            mu, sd = m.mean(0), m.std(0)
            ax.plot(s, mu, color=colours[k], lw=2.2, label=f"k={k} (n={len(sel)})")
            ax.fill_between(s, mu - sd, mu + sd, color=colours[k], alpha=0.12, lw=0)
        sm = summaries[name]
        rho = sm["spearman_mean"]
        ax.set_title(f"({letter}) {EMBEDDINGS[name][0]}", fontsize=9.5)
        ax.text(0.03, 0.97, f"Spearman mean {rho:.2f}\nrho>0.8: {100 * sm['frac_rho_gt_0.8']:.0f}%"
                if rho is not None else "Spearman undefined", transform=ax.transAxes, va="top", fontsize=8.5,
                bbox=dict(boxstyle="round", fc="white", ec="0.8", alpha=0.9))
        ax.set_xlim(kmax, 0)  # time runs left to right: the goal is reached at the right edge
        ax.set_xlabel("steps to goal (g - t')")
        ax.set_ylabel("cosine distance D(t', g)")
        ax.grid(alpha=0.3)
    axes[0][-1].legend(fontsize=7.5, loc="upper right")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def format_table(summaries: dict) -> str:
    head = (f"{'embedding':<15}{'curves':>7}{'rho mean':>10}{'rho med':>9}{'rho>0.8':>9}{'D start':>9}{'D goal':>9}"
            f"{'D s=1':>8}{'D s=2':>8}{'D s=3':>8}{'<0.02 at s=0/1/2/3':>21}")
    lines = [head, "-" * len(head)]

    def f(v, p=3):
        return f"{v:.{p}f}" if v is not None else "n/a"

    for name, s in summaries.items():
        at = s.get("dist_at_steps", {})
        means = "".join(f"{f(at[k]['mean'] if at.get(k) else None):>8}" for k in "123")
        shares = " / ".join(f"{100 * at[k]['below_0.02']:.0f}%" if at.get(k) else "n/a" for k in "0123")
        lines.append(f"{name:<15}{s['n_curves']:>7}{f(s['spearman_mean']):>10}{f(s['spearman_median']):>9}"
                     f"{100 * s['frac_rho_gt_0.8']:>8.0f}%{f(s['dist_at_start_mean']):>9}"
                     f"{f(s['dist_at_goal_mean']):>9}{means}  {shares:>19}")
    return "\n".join(lines)


def analyse(idm: str, bc: str | None, data: str, *, split: str = "validation", scene: str | None = "D",
            out: str = "outputs/embedding_distance", offsets=DEFAULT_OFFSETS, num_segments: int = 64,
            anchors_per_segment: int = 4, seed: int = 0, batch_size: int = 256, examples: int = 4,
            use_ema: bool = True, progress: bool = True) -> dict:
    """Run the analysis (see the module docstring); returns the JSON report dict (also written)."""
    t0 = time.time()
    # checkpoints first: cheap, and their errors should not wait for the data to decode
    idm_policy, idm_params, idm_meta, idm_dir = load_policy(idm, "idm", "--idm", use_ema)
    bc_loaded = load_policy(bc, "bc", "--bc", use_ema) if bc else None
    size = int(idm_policy.image_size)
    if bc_loaded and int(bc_loaded[0].image_size) != size:
        raise CheckpointMismatchError(f"--bc {bc_loaded[3]}: image size {bc_loaded[0].image_size} differs from the "
                                      f"IDM's {size}; both must read the same frames")
    table = FrameTable.load(data, split, height=size, width=size, progress=progress)
    for _, _, meta, d in (idm_policy, idm_params, idm_meta, idm_dir), *([bc_loaded] if bc_loaded else []):
        scene_lib.check_frames_match(table.scene_signature, meta.get("dataset_stats"), f"checkpoint {d!r}", data)
    curves = sample_curves(table, scene=scene, offsets=offsets, num_segments=num_segments,
                           anchors_per_segment=anchors_per_segment, seed=seed)
    frames = np.unique(np.concatenate([np.arange(c["anchor"], c["goal"] + 1) for c in curves]))
    print(f"{len(curves)} curves from {len({c['segment'] for c in curves})} segments of scene {scene} "
          f"({split}); embedding {len(frames)} frames", file=sys.stderr)

    norms = {"idm": depth_normalisation(idm_meta, table)}
    embs = {"idm": embed_frames(idm_policy, idm_params, table, frames, ("cur", "goal"), norms["idm"],
                                batch_size=batch_size, desc="embed idm", progress=progress)}
    if bc_loaded:
        norms["bc"] = depth_normalisation(bc_loaded[2], table)
        embs["bc"] = embed_frames(bc_loaded[0], bc_loaded[1], table, frames, ("cur",), norms["bc"],
                                  batch_size=batch_size, desc="embed bc", progress=progress)
    norms["raw"] = norms["idm"]

    dists, summaries = {}, {}
    for name, (_, src, q_cur, q_goal) in EMBEDDINGS.items():
        if src == "raw":
            dists[name] = raw_curve_distances(curves, table, norms["raw"], progress=progress)
        elif src in embs:
            members = int(getattr(idm_policy if src == "idm" else bc_loaded[0], "size", 1))
            dists[name] = curve_distances(curves, frames, embs[src][q_cur], embs[src][q_goal], members)
        else:
            continue
        summaries[name] = summarize(curves, dists[name])

    os.makedirs(out, exist_ok=True)
    title = f"scene {scene or 'all'}, {split}: {len(curves)} curves"
    main = [n for n in MAIN_PANELS if n in dists]
    plot(os.path.join(out, "embedding_distance.png"), main, curves, dists, summaries, examples=examples,
         seed=seed, title="cosine distance to a future ground-truth frame, " + title)
    plot(os.path.join(out, "embedding_distance_idm_queries.png"), IDM_PANELS, curves, dists, summaries,
         examples=examples, seed=seed, title="IDM embedding, query variants, " + title)
    npz = {"anchor": np.array([c["anchor"] for c in curves]), "offset": np.array([c["offset"] for c in curves]),
           "segment": np.array([c["segment"] for c in curves])}
    for name, d in dists.items():
        npz[f"{name}_distance"] = np.concatenate(d)  # curve i occupies offset[i] + 1 entries, t' = t..g
        npz[f"{name}_rho"] = summaries[name]["rho"]
    np.savez_compressed(os.path.join(out, "curves.npz"), **npz)

    ckpts = {"idm": {"dir": os.path.abspath(idm_dir), "step": idm_meta.get("step"), "depth_norm": norms["idm"]}}
    if bc_loaded:
        ckpts["bc"] = {"dir": os.path.abspath(bc_loaded[3]), "step": bc_loaded[2].get("step"),
                       "depth_norm": norms["bc"]}
    report = {
        "settings": {"data": os.path.abspath(data), "split": split, "scene": scene,
                     "offsets": sorted(int(k) for k in offsets), "num_segments": len({c["segment"] for c in curves}),
                     "anchors_per_segment": anchors_per_segment, "seed": seed, "use_ema": use_ema,
                     "num_curves": len(curves), "num_frames_embedded": int(len(frames)),
                     "image_size": size, "rho_threshold": RHO_THRESHOLD,
                     "rho": "Spearman(steps-to-goal, distance) per curve; +1 = distance falls monotonically"},
        "checkpoints": ckpts,
        "embeddings": {name: {"description": EMBEDDINGS[name][0], "query_current": EMBEDDINGS[name][2],
                              "query_goal": EMBEDDINGS[name][3],
                              **{k: v for k, v in s.items() if k != "rho"}} for name, s in summaries.items()},
        "wall_s": round(time.time() - t0, 2),
    }
    with open(os.path.join(out, "embedding_distance.json"), "w") as f:
        json.dump(report, f, indent=1)
    print(format_table(summaries))
    print(f"wrote {out}/embedding_distance.png, embedding_distance_idm_queries.png, embedding_distance.json, "
          "curves.npz", file=sys.stderr)
    return report


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--idm", default="runs/policy", help="IDM training workdir or its checkpoints/ folder")
    p.add_argument("--bc", default="runs/policy_bc", help="BC training workdir or checkpoints/ ('' to skip)")
    p.add_argument("--data", default="data/clover_rlds/1.0.0", help="RLDS dataset directory")
    p.add_argument("--split", default="validation")
    p.add_argument("--scene", default="D", help="only episodes on this scene ('' for all)")
    p.add_argument("--out", default="outputs/embedding_distance")
    p.add_argument("--offsets", default=",".join(map(str, DEFAULT_OFFSETS)), help="goal offsets k, comma-separated")
    p.add_argument("--num_segments", type=int, default=64, help="task segments sampled (0: all)")
    p.add_argument("--anchors_per_segment", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch_size", type=int, default=256, help="frames per jitted embedding call")
    p.add_argument("--examples", type=int, default=4, help="individual curves drawn per panel")
    p.add_argument("--raw_params", action="store_true", help="use the raw instead of the EMA parameters")
    p.add_argument("--no_progress", action="store_true")
    args = p.parse_args(argv)
    try:
        args.offsets = tuple(int(k) for k in args.offsets.split(",") if k.strip())
    except ValueError:
        p.error(f"--offsets must be comma-separated integers, got {args.offsets!r}")
    return args


def main(argv=None):
    a = parse_args(sys.argv[1:] if argv is None else argv)
    analyse(a.idm, a.bc or None, a.data, split=a.split, scene=a.scene or None, out=a.out, offsets=a.offsets,
            num_segments=a.num_segments, anchors_per_segment=a.anchors_per_segment, seed=a.seed,
            batch_size=a.batch_size, examples=a.examples, use_ema=not a.raw_params, progress=not a.no_progress)


if __name__ == "__main__":
    from clover_jax.compile_cache import enable_compilation_cache

    enable_compilation_cache()
    main()
