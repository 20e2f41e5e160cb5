"""The paper's two figures, drawn with matplotlib's Agg backend (no display needed)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt


def plot_stitching(result: dict, path: Path) -> None:
    n = result["localizations_in_new_map"][1:]
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    for ax, key, unit in ((axes[0], "translation_m", "m"), (axes[1], "rotation_deg", "deg")):
        rows = result[key][1:]
        ax.fill_between(n, [r["p5"] for r in rows], [r["p95"] for r in rows], alpha=0.3, label="5th-95th pct")
        ax.plot(n, [r["p50"] for r in rows], "o-", label="median")
        ax.set_xlabel("localizations in the new map")
        ax.set_ylabel(f"stitching error ({unit})")
        ax.grid(alpha=0.3)
        base = result[key][0]["p50"]
        ax.set_title(f"{key.split('_')[0]} (unstitched median {base:.1f} {unit})", fontsize=9)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_selector(result: dict, path: Path) -> None:
    c = result["cycles"]
    rows = result["correct_rank"]
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.fill_between(c, [r["p5"] for r in rows], [r["p95"] for r in rows], alpha=0.3, label="5th-95th pct")
    ax.plot(c, [r["mean"] for r in rows], "o-", label="mean rank")
    ax.set_xlabel("localization cycles")
    ax.set_ylabel("rank of the correct service")
    ax.set_ylim(0.8, None)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
