"""Plots of a run, drawn from its output folder only (so `swarm report DIR` can redraw them):
total dirt over time (paper Fig. 2 left) and the arena at start and end (Fig. 2 right: cells
shaded red by dirt, robots coloured by species)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np


class ReportError(RuntimeError):
    pass


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def read_metrics(folder: Path) -> dict[str, np.ndarray]:
    with open(folder / "metrics.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        return {}
    return {k: np.array([float(r[k]) if r[k] not in ("", "nan") else np.nan for r in rows]) for k in rows[0]}


def plot_dirt(folder: Path) -> Path:
    plt = _plt()
    trace = np.load(folder / "trace.npy")
    metrics = read_metrics(folder)
    summary = json.loads((folder / "summary.json").read_text()) if (folder / "summary.json").exists() else {}
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(np.arange(1, trace.size + 1), trace, color="firebrick", lw=1, label="total dirt")
    if metrics and not np.all(np.isnan(metrics.get("dirt_sweep", [np.nan]))):
        ax.plot(metrics["tick"], metrics["dirt_sweep"], color="tab:blue", lw=1, label="sweep zone")
        ax.plot(metrics["tick"], metrics["dirt_vacuum"], color="tab:green", lw=1, label="vacuum zone")
    title = f"{summary.get('scenario', '')} seed {summary.get('seed', '')} ({summary.get('policy', '')})"
    if "steady_dirt_per_cell" in summary:
        title += f": steady {summary['steady_dirt_per_cell']:.1f} a cell"
    ax.legend(loc="upper right")
    return _save_dirt_plot(plt, fig, ax, title, folder / "dirt.png")


def _save_dirt_plot(plt, fig, ax, title: str, path: Path) -> Path:
    ax.set_xlabel("step")
    ax.set_ylabel("total dirt")
    ax.set_title(title)
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_arena(folder: Path, which: str) -> Path:
    plt = _plt()
    snap = np.load(folder / f"arena_{which}.npz")
    dirt, pos, species = snap["dirt"], snap["pos"], snap["species"]
    if species.size != len(pos):  # robots' folders not merged in (yet): species unknown, one colour
        species = np.zeros(len(pos), dtype=np.int64)
    d_max = float(snap["d_max"])
    h, w = dirt.shape
    fig, ax = plt.subplots(figsize=(6.4, 6.4 * h / w + 0.6))
    shade = np.ma.masked_invalid(dirt)
    cmap = plt.get_cmap("Reds").copy()
    cmap.set_bad("dimgray")
    ax.imshow(shade, origin="lower", cmap=cmap, vmin=0, vmax=d_max, extent=(0, w, 0, h))
    palette = plt.get_cmap("tab10")
    colours = np.array([palette(int(s) % 10) for s in species]).reshape(-1, 4)
    active = snap["active"] if "active" in snap else np.ones(len(pos), bool)
    tools = snap["tool"] if "tool" in snap else np.ones(len(pos), dtype=int)
    two_tools = bool(snap["two_task"]) if "two_task" in snap else False
    for tool, marker, label in ((1, "o", "sweep tool"), (2, "s", "vacuum tool")):
        sel = active & (tools == tool) if two_tools else (active if tool == 1 else np.zeros_like(active))
        if sel.any():
            ax.scatter(pos[sel, 0], pos[sel, 1], s=60, c=colours[sel], marker=marker, edgecolors="black",
                       linewidths=0.8, label=label if two_tools else None)
    if two_tools:
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.01), ncol=2, frameon=False)
    n_species = int(snap["species"].max() + 1) if snap["species"].size else 0
    ax.set_title(f"step {int(snap['tick'])}: {n_species} species, mean dirt {np.nanmean(dirt):.1f} a cell")
    ax.set_xlim(0, w)
    ax.set_ylim(0, h)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    fig.tight_layout()
    path = folder / f"arena_{which}.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def draw_report(folder: Path) -> list[Path]:
    """(Re)draw every plot of a run folder; returns the files written."""
    folder = Path(folder)
    if not (folder / "trace.npy").exists():
        raise ReportError(f"{folder} holds no finished run (no trace.npy); give the --out folder of a run")
    out = [plot_dirt(folder)]
    for which in ("start", "end"):
        if (folder / f"arena_{which}.npz").exists():
            out.append(plot_arena(folder, which))
    return out


def plot_sweep(folder: Path, seeds: list[int], title: str) -> Path:
    """Every seed's total dirt (thin) and their mean (bold), like the paper's Fig. 2 left."""
    plt = _plt()
    paths = [folder / f"seed-{s}" / "trace.npy" for s in seeds]
    traces = [np.load(p) for p in paths if p.exists()]
    fig, ax = plt.subplots(figsize=(7, 4))
    for t in traces:
        ax.plot(np.arange(1, t.size + 1), t, color="firebrick", lw=0.5, alpha=0.35)
    if traces:
        n = min(t.size for t in traces)
        mean = np.mean([t[:n] for t in traces], axis=0)
        ax.plot(np.arange(1, n + 1), mean, color="darkred", lw=1.8, label=f"total, mean of {len(traces)} seeds")
        seed_dirs = [folder / f"seed-{s}" for s in seeds]
        zone_rows = [read_metrics(d) for d in seed_dirs if (d / "metrics.csv").exists()]
        zone_rows = [m for m in zone_rows if m and not np.all(np.isnan(m["dirt_sweep"]))]
        if zone_rows:
            k = min(m["tick"].size for m in zone_rows)
            ticks = zone_rows[0]["tick"][:k]
            for zone, colour in (("sweep", "tab:blue"), ("vacuum", "tab:green")):
                ax.plot(ticks, np.mean([m[f"dirt_{zone}"][:k] for m in zone_rows], axis=0), color=colour, lw=1.4,
                        label=f"{zone} zone, mean")
        ax.legend(loc="upper right")
    return _save_dirt_plot(plt, fig, ax, title, folder / "sweep_dirt.png")
