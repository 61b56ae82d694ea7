"""A run's report: the paper's figures as PNG (matplotlib, Agg) and ``report.md`` with the metrics table.

The same code serves ``mavswarm run`` (fed live) and ``mavswarm analyze`` (fed from the MCAP), so both write
the same report for the same run:

- ``obstacle_distance.png``: distance of each MAV to the surface of its closest obstacle over time (Fig. 3/6);
- ``neighbour_distance.png``: distance of each MAV to its closest neighbour over time (Fig. 4/7);
- ``snapshots.png``: the swarm from above and from the side at several times, with obstacles, goal and the
  trail of the last seconds (Fig. 5/8);
- ``localization_error.png``: error of every confirmed track against the true range of its neighbour.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from mavswarm.recorder.metrics import MetricsAccumulator

SNAPSHOTS = 4
TRAIL_S = 3.0
FIGURES = ("obstacle_distance.png", "neighbour_distance.png", "snapshots.png", "localization_error.png")


def _time_plot(path: Path, t: np.ndarray, D: np.ndarray, title: str, ylabel: str, lines: list[tuple[float, str]]) -> None:
    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=110)
    ax.plot(t, D, lw=0.8, alpha=0.8)
    for y, label in lines:
        ax.axhline(y, color="k", ls="--", lw=1.0, label=label)
    ax.set_xlabel("time [s]")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if lines:
        ax.legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _snapshots(path: Path, acc: MetricsAccumulator, t: np.ndarray, X: np.ndarray) -> None:
    times = np.linspace(t[0], t[-1], SNAPSHOTS)
    lo, hi = X.reshape(-1, 3).min(axis=0), X.reshape(-1, 3).max(axis=0)
    if len(acc.obstacles):
        c_all = np.concatenate([acc.obstacles.centres(tk) for tk in (t[0], t[-1])])
        r = np.tile(acc.obstacles.radius, 2)[:, None]
        lo, hi = np.minimum(lo, (c_all - r).min(axis=0)), np.maximum(hi, (c_all + r).max(axis=0))
    if acc.goal is not None:
        lo, hi = np.minimum(lo, acc.goal), np.maximum(hi, acc.goal)
    span = hi - lo + 2.0
    # one row per time, top view | side view, each panel shaped like the scene it shows
    panel_w = 6.5
    row_h = float(np.clip(panel_w * max(span[1], span[2]) / span[0], 1.6, 6.0)) + 0.8
    fig, axes = plt.subplots(SNAPSHOTS, 2, figsize=(2 * panel_w + 1, SNAPSHOTS * row_h), dpi=100, squeeze=False)
    pad = 1.0
    for row, ts in enumerate(times):
        k = int(np.searchsorted(t, ts, side="right") - 1)
        k0 = int(np.searchsorted(t, t[k] - TRAIL_S))
        for col, (a, b, names) in enumerate(((0, 1, ("x [m]", "y [m]")), (0, 2, ("x [m]", "z [m]")))):
            ax = axes[row, col]
            for i in range(X.shape[1]):
                ax.plot(X[k0:k + 1, i, a], X[k0:k + 1, i, b], lw=0.7, color="tab:blue", alpha=0.5)
            ax.scatter(X[k, :, a], X[k, :, b], s=14, color="tab:blue", zorder=3)
            for c, rad in zip(acc.obstacles.centres(t[k]), acc.obstacles.radius):
                ax.add_patch(plt.Circle((c[a], c[b]), rad, color="0.55", alpha=0.6))
            if acc.goal is not None:
                ax.scatter([acc.goal[a]], [acc.goal[b]], marker="*", s=160, color="tab:green", zorder=4)
            ax.set_xlim(lo[a] - pad, hi[a] + pad)
            ax.set_ylim(lo[b] - pad, hi[b] + pad)
            ax.set_aspect("equal")
            ax.set_xlabel(names[0])
            ax.set_ylabel(names[1])
            ax.grid(alpha=0.3)
            ax.set_title(f"t = {t[k]:.1f} s, {'from above' if col == 0 else 'from the side'}")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _against_range(path: Path, r: np.ndarray, y: np.ndarray, x_max: float, what: str, none: str, xlabel: str,
                   ylabel: str, title: str, band: bool = False) -> None:
    """A scatter of ``y`` against true range ``r`` with the median per range bin (and, with ``band``, the
    5-95 % band and the zero line)."""
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=110)
    if len(r):
        ax.scatter(r, y, s=2, alpha=0.25 if not band else 0.2, color="tab:blue", label=what)
        edges = np.linspace(0.0, max(x_max, float(r.max())) + 1e-9, 13)
        mids, med, lo, hi = [], [], [], []
        for a, b in zip(edges[:-1], edges[1:]):
            sel = (r >= a) & (r < b)
            if sel.sum() >= 5:
                mids.append(0.5 * (a + b))
                med.append(float(np.median(y[sel])))
                lo.append(float(np.percentile(y[sel], 5)))
                hi.append(float(np.percentile(y[sel], 95)))
        ax.plot(mids, med, "o-", color="tab:red", label="median per range bin")
        if band:
            ax.fill_between(mids, lo, hi, color="tab:red", alpha=0.15, label="5-95 %")
            ax.axhline(0.0, color="k", lw=0.8)
        ax.legend(loc="upper left")
    else:
        ax.text(0.5, 0.5, none, ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _localization(path: Path, E: np.ndarray, sensing_range: float) -> None:
    _against_range(path, E[:, 0], E[:, 1], sensing_range, "confirmed tracks", "no tracks were published",
                   "true range to the neighbour [m]", "track position error [m]", "Localization error against range")


def _detector(path: Path, E: np.ndarray) -> None:
    """Image mode: each detected pattern's range error against its true range."""
    _against_range(path, E[:, 0], 100 * E[:, 1] / np.maximum(E[:, 0], 1e-9), 0.0, "patterns", "no pattern was reported",
                   "true range to the pattern [m]", "range error [% of range]", "Image detector: range error against range",
                   band=True)


def write_report(out: Path, metrics: dict, acc: MetricsAccumulator) -> Path:
    """Write the figures and ``report.md`` into ``out``; returns the report's path."""
    out.mkdir(parents=True, exist_ok=True)
    title = (f"mavswarm run: {metrics.get('scenario')}, {metrics.get('agents')} agents, seed {metrics.get('seed')}, "
             f"{metrics.get('mode')}")
    t, X = acc.truth_history()
    figs: list[tuple[str, str]] = []
    if len(t):
        D = np.stack(acc.nn_hist)
        D[~np.isfinite(D)] = np.nan  # a lone MAV has no neighbour
        if len(acc.obstacles):
            _time_plot(out / FIGURES[0], t, np.stack(acc.obstacle_hist), "Distance to the closest obstacle (Fig. 3/6)",
                       "distance to obstacle surface [m]", [(acc.collision_radius, "collision radius")])
            figs.append(("Distance of each MAV to the closest obstacle", FIGURES[0]))
        _time_plot(out / FIGURES[1], t, D, "Distance to the closest neighbour (Fig. 4/7)", "distance [m]",
                   [(2 * acc.collision_radius, "contact (2 x collision radius)")])
        figs.append(("Distance of each MAV to its closest neighbour", FIGURES[1]))
        _snapshots(out / FIGURES[2], acc, t, X)
        figs.append(("Snapshots from above and from the side (Fig. 5/8)", FIGURES[2]))
    _localization(out / FIGURES[3], acc.localization_errors(), acc.sensing_range)
    figs.append(("Localization error against range", FIGURES[3]))
    if acc.body_side:
        _detector(out / "detector_range_error.png", acc.detector_errors())
        figs.append(("The image detector's range error against range", "detector_range_error.png"))
    rows = "\n".join(f"| `{k}` | {_fmt(v)} |" for k, v in metrics.items())
    body = [f"# {title}", ""]
    cut = metrics.get("recording_cut")
    if cut:
        at = "?" if cut.get("at_s") is None else f"{cut['at_s']:.1f}"
        body += [f"**The recording was cut at t = {at} s** ({cut.get('reason')}): everything below describes the run "
                 "only up to there.", ""]
    body += ["| metric | value |", "|---|---|", rows, ""]
    if not len(acc.obstacles):
        body += ["This scenario has no obstacles: no obstacle-distance figure.", ""]
    for caption, name in figs:
        body += [f"## {caption}", "", f"![{caption}]({name})", ""]
    path = out / "report.md"
    path.write_text("\n".join(body))
    return path


def _fmt(v: object) -> str:
    if v is None:
        return "null"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)
