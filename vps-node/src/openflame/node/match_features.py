"""Step 2: image pairs (exhaustive, or top-N by global descriptor) and their feature matches.

Matches go to one ``matches.npz`` keyed ``"<name1>\\t<name2>"``; a re-run only matches the
pairs that are missing, so the step resumes.
"""

from __future__ import annotations

import itertools
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from .extract_features import load_features
from .files import atomic_save_npz
from .matching import match_mutual_nn

SEP = "\t"  # zip member names (npz keys) cannot hold NUL


def pairs_exhaustive(names: list[str]) -> list[tuple[str, str]]:
    return list(itertools.combinations(sorted(names), 2))


def pairs_from_retrieval(names: list[str], globals_: dict[str, np.ndarray], num: int) -> list[tuple[str, str]]:
    """Each image with its ``num`` most similar others (by global-descriptor cosine), deduplicated."""
    names = sorted(names)
    if num >= len(names) - 1:
        return pairs_exhaustive(names)
    G = np.stack([globals_[n] for n in names])
    sim = G @ G.T
    np.fill_diagonal(sim, -np.inf)
    pairs = set()
    for i, row in enumerate(sim):
        for j in np.argsort(-row, kind="stable")[:num]:
            pairs.add(tuple(sorted((names[i], names[int(j)]))))
    return sorted(pairs)


def main(pairs: list[tuple[str, str]], features_dir: Path, out_path: Path, match_conf: dict[str, Any]) -> Path:
    done: dict[str, np.ndarray] = {}
    if out_path.exists():
        with np.load(out_path) as z:
            done = {k: z[k] for k in z.files}
    todo = [p for p in pairs if SEP.join(p) not in done]
    cache: dict[str, np.ndarray] = {}

    def desc(name: str) -> np.ndarray:
        if name not in cache:
            cache[name] = load_features(features_dir, name)["descriptors"].astype(np.float32)
        return cache[name]

    for a, b in tqdm(todo, desc="matching", unit="pair"):
        done[SEP.join((a, b))] = match_mutual_nn(desc(a), desc(b), **match_conf)
    if todo or not out_path.exists():
        atomic_save_npz(out_path, done)
    return out_path


def load_matches(path: Path) -> dict[tuple[str, str], np.ndarray]:
    with np.load(path) as z:
        return {tuple(k.split(SEP)): z[k] for k in z.files}
