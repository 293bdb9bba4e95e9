"""Human path prediction on real pedestrians: ETH/UCY loading, windows, metrics, evaluation, plots.

Data layout (the ETH/UCY leave-one-scene-out splits): ``<root>/<scene>/{train,val,test}/*.txt``,
rows ``frame ped_id x y`` (whitespace separated, metres), consecutive annotated frames 0.4 s
apart. Any folder in that layout works, and so does a single file of such rows.

Windows follow the Social-GAN loader (Gupta et al., CVPR 2018), the standard protocol:
the sorted distinct frame numbers of a file are the time axis (gaps in frame numbers are
not treated specially, as in every published result on these files); a window is
``obs_len + pred_len`` consecutive frames, stride 1; a pedestrian counts in it when present
in all of its frames, and a window is kept only when it holds at least ``min_peds`` (2)
such pedestrians — the rule that drops single-pedestrian windows.

Metrics (metres): ADE = mean over windows and predicted steps of the L2 error;
FDE = mean over windows of the L2 error at the last step; RMSE = √(mean of squared L2 error
over windows and steps), the thesis's measure (seed §6).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from asfm.daemon.model.predictor import (
    ConstantVelocity,
    DifferentialRegression,
    DirectHeadingMLP,
)

SCENES = ("eth", "hotel", "univ", "zara1", "zara2")
SPLITS = ("train", "val", "test")
DT_S = 0.4  # the annotation step of every ETH/UCY file (nominal; biwi_eth is really ≈ 0.67 s)

# the two evaluation protocols: (observed positions, predicted steps), each step DT_S
STANDARD = {"name": "standard", "obs_len": 8, "pred_len": 12}  # 3.2 s observed, 4.8 s forecast
THESIS = {"name": "thesis", "obs_len": 6, "pred_len": 10}  # 5 differences observed, 10 steps


# --------------------------------------------------------------------------- loading


@dataclass(frozen=True)
class Recording:
    """One annotation file as a dense array: positions (F, N, 2) with NaN where absent."""

    path: str
    frames: np.ndarray  # (F,) sorted distinct frame numbers
    ped_ids: np.ndarray  # (N,)
    positions: np.ndarray  # (F, N, 2) metres


def read_recording(path) -> Recording:
    """Read a ``frame ped_id x y`` file. Raises ValueError naming the file and the problem."""
    p = Path(path)
    try:
        rows = np.loadtxt(p, ndmin=2, dtype=float)
    except OSError as exc:
        raise ValueError(f"{p}: cannot read: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise ValueError(f"{p}: not a table of numbers 'frame ped_id x y' ({exc})") from None
    if rows.size == 0:
        raise ValueError(f"{p}: no rows")
    if rows.shape[1] != 4:
        raise ValueError(f"{p}: expected 4 columns 'frame ped_id x y', found {rows.shape[1]}")
    if not np.all(np.isfinite(rows)):
        raise ValueError(f"{p}: holds non-finite values")
    frames, fi = np.unique(rows[:, 0], return_inverse=True)
    peds, pi = np.unique(rows[:, 1], return_inverse=True)
    if len(np.unique(fi * len(peds) + pi)) != len(rows):
        raise ValueError(f"{p}: a pedestrian appears twice in the same frame")
    pos = np.full((len(frames), len(peds), 2), np.nan)
    pos[fi, pi] = rows[:, 2:4]
    return Recording(str(p), frames, peds, pos)


def extract_windows(rec: Recording, seq_len: int, min_peds: int = 2) -> np.ndarray:
    """All (W, seq_len, 2) windows of pedestrians present in all ``seq_len`` frames, from
    windows (stride 1) holding at least ``min_peds`` such pedestrians. Ordered by start
    frame, then pedestrian."""
    if seq_len < 2:
        raise ValueError(f"seq_len must be >= 2, got {seq_len}")
    pos = rec.positions
    F, N, _ = pos.shape
    if F < seq_len:
        return np.empty((0, seq_len, 2))
    present = ~np.isnan(pos[..., 0])
    csum = np.concatenate([np.zeros((1, N), dtype=np.int64), np.cumsum(present, axis=0)])
    full = (csum[seq_len:] - csum[:-seq_len]) == seq_len  # (F - seq_len + 1, N)
    keep = full & (full.sum(axis=1) >= min_peds)[:, None]
    start, ped = np.nonzero(keep)
    return pos[start[:, None] + np.arange(seq_len), ped[:, None]]


def recording_tracks(rec: Recording, min_len: int = 2) -> list[np.ndarray]:
    """Each pedestrian's runs of consecutive frames as (T, 2) tracks (for the recursive fit)."""
    present = ~np.isnan(rec.positions[..., 0])
    out = []
    for j in range(present.shape[1]):
        idx = np.flatnonzero(present[:, j])
        if len(idx) == 0:
            continue
        for run in np.split(idx, np.flatnonzero(np.diff(idx) != 1) + 1):
            if len(run) >= min_len:
                out.append(rec.positions[run, j])
    return out


def split_files(root, scene: str, split: str) -> list[Path]:
    d = Path(root) / scene / split
    files = sorted(d.glob("*.txt"))
    if not files:
        raise ValueError(f"{d}: no *.txt files (expected the <scene>/{{train,val,test}}/*.txt layout)")
    return files


def find_scenes(root) -> list[str]:
    """Scenes under ``root`` in the ETH/UCY layout (the standard five first, in order)."""
    r = Path(root)
    if not r.is_dir():
        raise ValueError(f"{r}: not a folder")
    found = [p.name for p in r.iterdir() if all((p / s).is_dir() for s in SPLITS)]
    ordered = [s for s in SCENES if s in found] + sorted(s for s in found if s not in SCENES)
    if not ordered:
        raise ValueError(f"{r}: no <scene>/{{train,val,test}}/ folders")
    return ordered


@dataclass
class Split:
    windows: np.ndarray  # (W, seq_len, 2)
    file_index: np.ndarray  # (W,) which file each window came from
    files: list[Path]
    tracks: list[np.ndarray]


def load_split(root, scene: str, split: str, seq_len: int, min_peds: int = 2) -> Split:
    files = split_files(root, scene, split)
    wins, idx, tracks = [], [], []
    for i, f in enumerate(files):
        rec = read_recording(f)
        w = extract_windows(rec, seq_len, min_peds)
        wins.append(w)
        idx.append(np.full(len(w), i))
        tracks.extend(recording_tracks(rec))
    return Split(np.concatenate(wins), np.concatenate(idx), files, tracks)


def all_training_files(root) -> list[Path]:
    """The union of every scene's ``train/`` files, one per file name (the splits overlap:
    each recording's training part appears in the train folder of every other scene)."""
    seen: dict[str, Path] = {}
    for scene in find_scenes(root):
        for f in split_files(root, scene, "train"):
            seen.setdefault(f.name, f)
    return [seen[k] for k in sorted(seen)]


def file_digest(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


# --------------------------------------------------------------------------- metrics


def ade_fde(pred: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """ADE and FDE (m) of predictions (W, K, 2) against truth (W, K, 2)."""
    e = np.linalg.norm(np.asarray(pred) - np.asarray(truth), axis=-1)
    return float(e.mean()), float(e[:, -1].mean())


def rmse(pred: np.ndarray, truth: np.ndarray) -> float:
    """√(mean squared L2 error) over windows and steps (m)."""
    d = np.asarray(pred) - np.asarray(truth)
    return float(math.sqrt(np.mean(np.sum(d * d, axis=-1))))


# --------------------------------------------------------------------------- models


IMPROVED = "heading regression + residual MLP"  # the improved model's row in the tables


def improved_model(obs_len: int, pred_len: int) -> DirectHeadingMLP:
    """The improved predictor for a protocol; settings chosen on the val splits (RESULTS.md)."""
    return DirectHeadingMLP(n_lags=obs_len - 1, horizon=pred_len, dt_s=DT_S)


def fit_models(train: Split, obs_len: int, pred_len: int, train_every: int = 1) -> dict:
    """The five models of the comparison table, fitted on one training split (the improved
    model on every ``train_every``-th window: > 1 only for quick checks). The linear direct
    heading regression is the improved model's own linear part (the same fit)."""
    gd = DifferentialRegression(n_lags=5, dt_s=DT_S, solver="rmsprop").fit(train.tracks)
    ls = DifferentialRegression(n_lags=5, dt_s=DT_S, solver="lstsq").fit(train.tracks)
    seq = obs_len + pred_len
    im = improved_model(obs_len, pred_len).fit_windows(train.windows[::train_every, :seq])
    return {
        "constant velocity": ConstantVelocity(dt_s=DT_S),
        "regression (RMSprop)": gd,
        "regression (least squares)": ls,
        "direct heading regression": im.linear_part(),
        IMPROVED: im,
    }


def score(model, windows: np.ndarray, obs_len: int, pred_len: int) -> dict:
    obs, fut = windows[:, :obs_len], windows[:, obs_len : obs_len + pred_len]
    p = model.predict(obs, steps=pred_len)
    a, f = ade_fde(p, fut)
    return {"ade_m": a, "fde_m": f, "rmse_m": rmse(p, fut), "n_windows": int(len(windows))}


def per_file_mean(model, split: Split, obs_len: int, pred_len: int) -> dict:
    """Metrics averaged over files (each recording counts once), used for selection on val."""
    rows = [
        score(model, split.windows[split.file_index == i], obs_len, pred_len)
        for i in np.unique(split.file_index)
    ]
    return {k: float(np.mean([r[k] for r in rows])) for k in ("ade_m", "fde_m", "rmse_m")}


@dataclass
class Evaluation:
    rows: list[dict]  # one per (protocol, scene, split, model)
    cost_histories: dict  # scene -> (rmsprop cost history, lstsq cost)
    examples: dict  # scene -> (windows, {model name: predictions}) of the standard protocol
    protocols: list[dict]

    def table(self, protocol: str = "standard", split: str = "test") -> tuple[list[str], list[str], dict]:
        """(models, scenes + 'average', {(model, scene): row}) for one protocol and split."""
        rows = [r for r in self.rows if r["protocol"] == protocol and r["split"] == split]
        models = list(dict.fromkeys(r["model"] for r in rows))
        scenes = list(dict.fromkeys(r["scene"] for r in rows))
        return models, scenes, {(r["model"], r["scene"]): r for r in rows}


def evaluate_ethucy(
    root,
    scenes: Sequence[str] | None = None,
    protocols: Sequence[dict] = (STANDARD, THESIS),
    progress: Callable[[str], None] | None = None,
    n_examples: int = 4,
    train_every: int = 1,
) -> Evaluation:
    """Train on each scene's train/, report on val/ and test/, for every protocol and model.
    Adds an 'average' pseudo-scene per (protocol, split, model): the mean over scenes.
    ``train_every`` > 1 fits the improved model on a subsample (quick checks only)."""
    scenes = list(scenes) if scenes else find_scenes(root)
    rows: list[dict] = []
    costs: dict = {}
    examples: dict = {}
    for proto in protocols:
        o, k = proto["obs_len"], proto["pred_len"]
        seq = o + k
        for scene in scenes:
            if progress:
                progress(f"{proto['name']}: {scene}: fitting")
            train = load_split(root, scene, "train", seq)
            models = fit_models(train, o, k, train_every)
            if proto is protocols[0]:
                costs[scene] = (
                    models["regression (RMSprop)"].cost_history_,
                    float(models["regression (least squares)"].cost_history_[-1]),
                )
            for split in ("val", "test"):
                data = load_split(root, scene, split, seq)
                for name, m in models.items():
                    r = score(m, data.windows, o, k)
                    if split == "val":
                        r.update({f"file_mean_{kk}": v for kk, v in per_file_mean(m, data, o, k).items()})
                    rows.append(
                        {"protocol": proto["name"], "scene": scene, "split": split, "model": name, **r}
                    )
                if split == "test" and proto is protocols[0]:
                    pick = np.random.default_rng(0).choice(
                        len(data.windows), size=min(n_examples, len(data.windows)), replace=False
                    )
                    w = data.windows[np.sort(pick)]
                    examples[scene] = (w, {n: m.predict(w[:, :o], steps=k) for n, m in models.items()}, o)
    # the five-scene average
    for proto in protocols:
        for split in ("val", "test"):
            sel = [r for r in rows if r["protocol"] == proto["name"] and r["split"] == split]
            for name in dict.fromkeys(r["model"] for r in sel):
                rs = [r for r in sel if r["model"] == name]
                avg = {kk: float(np.mean([r[kk] for r in rs])) for kk in ("ade_m", "fde_m", "rmse_m")}
                rows.append(
                    {
                        "protocol": proto["name"],
                        "scene": "average",
                        "split": split,
                        "model": name,
                        **avg,
                        "n_windows": int(sum(r["n_windows"] for r in rs)),
                    }
                )
    return Evaluation(rows, costs, examples, list(protocols))


def evaluate_file(path, model, obs_len: int = 8, pred_len: int = 12) -> list[dict]:
    """Ad-hoc evaluation of ``model`` and constant velocity on one ``frame ped_id x y`` file."""
    rec = read_recording(path)
    w = extract_windows(rec, obs_len + pred_len)
    if len(w) == 0:
        raise ValueError(f"{path}: no window of {obs_len + pred_len} frames with two or more pedestrians")
    out = []
    for name, m in (
        ("constant velocity", ConstantVelocity(dt_s=DT_S)),
        (getattr(model, "name", "model"), model),
    ):
        out.append(
            {
                "protocol": "standard",
                "scene": Path(path).name,
                "split": "file",
                "model": name,
                **score(m, w, obs_len, pred_len),
            }
        )
    return out


def train_default(root, progress: Callable[[str], None] | None = None) -> tuple[DirectHeadingMLP, dict]:
    """The shipped default: the improved model (standard protocol) on all training splits."""
    files = all_training_files(root)
    seq = STANDARD["obs_len"] + STANDARD["pred_len"]
    wins = []
    for f in files:
        if progress:
            progress(f"reading {f}")
        wins.append(extract_windows(read_recording(f), seq))
    w = np.concatenate(wins)
    model = improved_model(STANDARD["obs_len"], STANDARD["pred_len"])
    if progress:
        progress(f"fitting {model.name} on {len(w)} windows")
    model.fit_windows(w)
    trained_on = {
        "dataset": "ETH/UCY leave-one-scene-out splits, union of the train/ folders",
        "files": {f.name: file_digest(f) for f in files},
        "n_windows": int(len(w)),
        "windows": f"{seq} frames, stride 1, pedestrians present in all frames, >= 2 per window",
        "dt_s": DT_S,
        "command": "asfm predict train --data DIR --out FILE",
    }
    model.trained_on_ = trained_on
    return model, trained_on


# --------------------------------------------------------------------------- output


def format_table(ev: Evaluation, protocol: str = "standard", split: str = "test") -> str:
    """Markdown table: one row per model, ADE/FDE (or RMSE for the thesis protocol) per scene."""
    models, scenes, cell = ev.table(protocol, split)
    thesis = protocol == "thesis"
    head = "| model | " + " | ".join(scenes) + " |"
    sep = "|---|" + "---|" * len(scenes)
    lines = [head, sep]
    for m in models:
        vals = []
        for s in scenes:
            r = cell[(m, s)]
            vals.append(f"{r['rmse_m']:.3f}" if thesis else f"{r['ade_m']:.3f} / {r['fde_m']:.3f}")
        lines.append(f"| {m} | " + " | ".join(vals) + " |")
    return "\n".join(lines)


def write_csv(rows: list[dict], path) -> None:
    import csv

    keys = list(dict.fromkeys(k for r in rows for k in r))
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)


def plot_cost_history(ev: Evaluation, path) -> None:
    """Cost J versus RMSprop iteration, one curve per scene, least-squares optimum dashed
    (thesis Fig 5.6)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for scene, (hist, best) in ev.cost_histories.items():
        (line,) = ax.plot(np.arange(1, len(hist) + 1), hist, label=f"{scene} ({len(hist)} it.)")
        ax.axhline(best, color=line.get_color(), ls="--", lw=0.8)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("RMSprop iteration")
    ax.set_ylabel("cost J(w) [m²]")
    ax.set_title("Differential regression fit (dashed: least-squares cost)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_examples(ev: Evaluation, path, scene: str | None = None) -> None:
    """Forecast versus truth for a few test windows of one scene (thesis Fig 6.2)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scene = scene or next(iter(ev.examples))
    w, preds, o = ev.examples[scene]
    n = len(w)
    fig, axes = plt.subplots(1, n, figsize=(3.2 * n, 3.4), squeeze=False)
    for i, ax in enumerate(axes[0]):
        ax.plot(w[i, :o, 0], w[i, :o, 1], "k.-", label="observed")
        ax.plot(w[i, o - 1 :, 0], w[i, o - 1 :, 1], "g.-", label="truth")
        for name, p in preds.items():
            ax.plot(
                np.r_[w[i, o - 1, 0], p[i, :, 0]], np.r_[w[i, o - 1, 1], p[i, :, 1]], ".--", ms=3, label=name
            )
        ax.set_aspect("equal", "datalim")
        ax.set_xlabel("x [m]")
        if i == 0:
            ax.set_ylabel("y [m]")
    axes[0, 0].legend(fontsize=6)
    fig.suptitle(f"{scene} test windows: forecast vs truth (8 observed, 12 predicted at 0.4 s)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
