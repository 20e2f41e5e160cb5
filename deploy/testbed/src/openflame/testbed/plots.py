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


def plot_selector(results: dict[str, dict], path: Path) -> None:
    """Mean rank of the correct service per cycle (left) and the fraction of trials where it is
    first (right), one line per case."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for case, r in results.items():
        c = r["cycles"]
        axes[0].plot(c, [x["mean"] for x in r["correct_rank"]], "o-", ms=3, label=case)
        axes[1].plot(c, r["correct_first_fraction"], "o-", ms=3, label=case)
    axes[0].set_ylabel("mean rank of the correct service")
    axes[0].set_ylim(0.8, None)
    axes[1].set_ylabel("correct service first (fraction of trials)")
    axes[1].set_ylim(0.0, 1.02)
    for ax in axes:
        ax.set_xlabel("localization cycles")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_real(result: dict, path: Path) -> None:
    """Stitching error against answers in the second map, real trajectory (median and p95)."""
    n = result["after_answers_in_b"]
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    for ax, key, unit in ((axes[0], "translation_m", "m"), (axes[1], "rotation_deg", "deg")):
        ax.fill_between(n, 0, result[f"{key}_p95"], alpha=0.25, label="95th pct")
        ax.plot(n, result[f"{key}_median"], "o-", label="median")
        ax.set_xlabel("localizations in the second map")
        ax.set_ylabel(f"stitching error ({unit})")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    off = result.get("time_offset_s", 0.0) or 0.0
    fig.suptitle(
        f"{Path(result['gt']).name} vs {Path(result['vio']).name}, {result['seeds']} seeds, "
        f"time offset {off * 1e3:+.1f} ms", fontsize=9,
    )  # fmt: skip
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
