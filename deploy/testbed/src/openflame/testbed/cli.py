"""``openflame demo`` and ``openflame eval ...``: the testbed's commands."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import typer


def _fail(msg: str, code: int = 2) -> None:
    typer.echo(f"openflame: {msg}", err=True)
    raise typer.Exit(code)


def demo(
    work_dir: Path = typer.Option(Path("out/demo"), help="where logs, zones, the plot and summary.json go"),
    cycles: int | None = typer.Option(None, help="localization cycles (default: the whole walk)"),
    seed: int = typer.Option(2026, help="seed of the building, the scans and the walk"),
    conf: str = typer.Option("sift", help="the nodes' named configuration"),
    step: float = typer.Option(1.0, help="metres walked per cycle"),
    keep: bool = typer.Option(False, help="keep the zone files after the run"),
    floors: int = typer.Option(2, min=1, max=2, help="storeys: 1 (three rooms) or 2 (and a studio upstairs)"),
    protocol_only: bool = typer.Option(False, "--protocol-only", help="only the in-process protocol walkthrough"),
    lat: float = typer.Option(40.44334, help="--protocol-only: the client's GPS latitude"),
    lon: float = typer.Option(-79.94372, help="--protocol-only: the client's GPS longitude"),
    accuracy: float = typer.Option(8.0, help="--protocol-only: the client's GPS accuracy radius, metres"),
) -> None:
    """Run a whole federation on this machine: registry, CoreDNS, a node per room (four rooms on two
    floors) and a walking client."""
    if not protocol_only:
        from .demo import run

        raise typer.Exit(run(work_dir, cycles, seed, conf, step, keep, storeys=floors))
    from .walkthrough import walkthrough

    walkthrough(lat, lon, accuracy)



eval_app = typer.Typer(
    help="The simulator's experiments (paper figures) and the real-trajectory stitching check. Each prints a "
    "summary table (--json: the JSON instead) and writes JSON and a plot to --out."
)


def _write(out: Path, name: str, result: dict, table: list[str], as_json: bool) -> None:
    out.mkdir(parents=True, exist_ok=True)
    clean = {k: v for k, v in result.items() if not k.startswith("_")}
    path = out / f"{name}.json"
    path.write_text(json.dumps(clean, indent=2) + "\n", encoding="utf-8")
    if as_json:
        typer.echo(json.dumps(clean))
        return
    for line in table:
        typer.echo(line)
    typer.echo(f"wrote {path} and {out / (name + '.png')}")


def _table(headers: list[str], rows: list[list[str]]) -> list[str]:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(headers)]
    line = "  ".join(h.ljust(w) for h, w in zip(headers, widths, strict=True))
    out = [line, "  ".join("-" * w for w in widths)]
    for r in rows:
        out.append("  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths, strict=True))))
    return out


#: Drift profiles ``--drift`` can fit: (ground truth, estimate) in ``shared/data/trajectories``.
DRIFT_SOURCES = {
    "v102": ("V102_groundtruth.csv", "V102.txt"),  # VIO on a micro aerial vehicle (EuRoC)
    "fr2_desk": ("fr2_desk_groundtruth.txt", "fr2_desk_ORB.txt"),  # hand-held RGB-D camera, ORB-SLAM
    "fr1_xyz": ("freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt"),  # hand-held, RGBD-SLAM
}


def _shared() -> Path:
    """The shared data folder: ``$OPENFLAME_SHARED``, else ``shared/`` beside the repository."""
    root = Path(__file__).resolve().parents[5]  # deploy/testbed/src/openflame/testbed/cli.py
    return Path(os.environ.get("OPENFLAME_SHARED", root.parent / "shared"))


def _cfg(
    vps_sigma_t: float, vps_sigma_r: float, drift_name: str = "v102", maps: str = "random", half_life: float = 3.0
):
    from openflame.client.trajectory import TrajectoryFormatError, read_trajectory

    from .evaluation import SimConfig
    from .simulator import DEFAULT_DRIFT, NO_DRIFT, fit_drift_profile

    if maps not in ("random", "gravity"):
        _fail(f"--maps must be random or gravity, got {maps!r}")
    if drift_name == "none":
        return SimConfig(vps_sigma_t, vps_sigma_r, NO_DRIFT, maps, half_life)
    if "," in drift_name:  # a trajectory pair of the user's own: GT,ESTIMATE
        gt, est = (Path(p.strip()) for p in drift_name.split(",", 1))
        try:
            drift = fit_drift_profile(read_trajectory(gt), read_trajectory(est), source=str(est))
        except (TrajectoryFormatError, ValueError) as e:
            _fail(f"--drift {drift_name}: {e}")
        return SimConfig(vps_sigma_t, vps_sigma_r, drift, maps, half_life)
    if drift_name not in DRIFT_SOURCES:
        names = ", ".join([*DRIFT_SOURCES, "none"])
        _fail(f"--drift must be one of {names}, or GT,ESTIMATE files; got {drift_name!r}")
    drift = DEFAULT_DRIFT
    shared = _shared() / "data" / "trajectories"
    gt, est = (shared / f for f in DRIFT_SOURCES[drift_name])
    if gt.exists() and est.exists():
        drift = fit_drift_profile(read_trajectory(gt), read_trajectory(est), source=str(est))
    elif drift_name != "v102":
        _fail(f"--drift {drift_name} needs {gt} and {est} (set OPENFLAME_SHARED to the shared folder)")
    return SimConfig(vps_sigma_t, vps_sigma_r, drift, maps, half_life)


_MAPS_HELP = (
    "random: maps in uniformly random frames (raw SfM, no gravity known); gravity: gravity-aligned "
    "maps with random headings that declare map.up, so the stitched transform turns about up only"
)
_DRIFT_HELP = (
    "VIO drift model, fitted to a real trajectory against its ground truth: v102 (EuRoC VIO, the default), "
    "fr2_desk, fr1_xyz (hand-held SLAM, from the shared data), none, or GT,ESTIMATE: two trajectory files "
    "(TUM, or EuRoC .csv) of your own"
)
_JSON_HELP = "print the result as one JSON object instead of the table"
_CASE_HELP = (
    "cases to run (repeatable; default all): classic, subtle-liar, intermittent-liar, consistent-liar, "
    "bad-answer, come-and-go"
)
_OFFSET_HELP = (
    "the estimate's clock minus the ground truth's, seconds, or 'auto' to estimate it from the rotation of "
    "both (the estimate is shifted back before pairing)"
)


@eval_app.command("stitching")
def eval_stitching(
    trials: int = typer.Option(500, min=1),
    seed: int = typer.Option(0),
    out: Path = typer.Option(Path("out/eval"), help="folder for stitching.json and stitching.png"),
    vps_sigma_t: float = typer.Option(0.05, help="VPS position noise per axis, m"),
    vps_sigma_r: float = typer.Option(1.0, help="VPS rotation noise per axis, degrees"),
    drift: str = typer.Option("v102", help=_DRIFT_HELP),
    maps: str = typer.Option("random", help=_MAPS_HELP),
    half_life: float = typer.Option(3.0, min=0.0, help="the stitcher's recency half-life in answers; 0: none"),
    as_json: bool = typer.Option(False, "--json", help=_JSON_HELP),
) -> None:
    """Stitching error vs number of localizations in the new map (paper Fig.: stitching)."""
    from .evaluation import run_stitching
    from .plots import plot_stitching

    r = run_stitching(trials, seed, cfg=_cfg(vps_sigma_t, vps_sigma_r, drift, maps, half_life))
    plot_stitching(r, out / "stitching.png")
    rows = [
        [str(n), f"{t['p50']:.3f}", f"{t['p95']:.3f}", f"{a['p50']:.2f}", f"{a['p95']:.2f}"]
        for n, t, a in zip(r["localizations_in_new_map"], r["translation_m"], r["rotation_deg"], strict=True)
    ]
    head = [f"stitching, {trials} trials, drift {r['config']['drift']['source'] or drift}, maps {maps}"]
    _write(out, "stitching", r, head + _table(["answers in B", "m p50", "m p95", "deg p50", "deg p95"], rows), as_json)


@eval_app.command("selector")
def eval_selector(
    trials: int = typer.Option(1000, min=1),
    seed: int = typer.Option(0),
    cycles: int = typer.Option(10, min=3, help="localization cycles per trial"),
    case: list[str] = typer.Option([], help=_CASE_HELP),
    out: Path = typer.Option(Path("out/eval"), help="folder for selector.json and selector.png"),
    vps_sigma_t: float = typer.Option(0.05, help="VPS position noise per axis, m"),
    vps_sigma_r: float = typer.Option(1.0, help="VPS rotation noise per axis, degrees"),
    drift: str = typer.Option("v102", help=_DRIFT_HELP),
    maps: str = typer.Option("random", help=_MAPS_HELP),
    as_json: bool = typer.Option(False, "--json", help=_JSON_HELP),
) -> None:
    """The correct service's rank vs localization cycles (paper Fig.: selector), per case."""
    from .evaluation import SELECTOR_CASES, run_selector
    from .plots import plot_selector

    cases = case or list(SELECTOR_CASES)
    bad = [c for c in cases if c not in SELECTOR_CASES]
    if bad:
        _fail(f"--case must be one of {', '.join(SELECTOR_CASES)}; got {', '.join(bad)}")
    cfg = _cfg(vps_sigma_t, vps_sigma_r, drift, maps)
    results = {c: run_selector(trials, seed, cycles=cycles, cfg=cfg, case=c) for c in cases}
    rows, weakest = [], None
    for c, r in results.items():
        f = r["correct_first_fraction"]
        # The weakest case is the one with the worst of: the correct service first (mean over
        # cycles 3..), never the liar first, and (for the liar cases) the liar quarantined in 3 cycles.
        liar = c not in ("bad-answer", "come-and-go")
        score = min(
            float(np.mean(f[2:])), 1.0 - max(r["liar_first_fraction"]),
            r["malicious_quarantined_within_3_fraction"] if liar else 1.0,
        )  # fmt: skip
        r["weakness"] = score
        if weakest is None or score < results[weakest]["weakness"]:
            weakest = c
        rows.append([
            c, f"{f[2]:.3f}", f"{f[-1]:.3f}", f"{float(np.mean(f[2:])):.3f}", f"{max(r['liar_first_fraction']):.3f}",
            f"{r['malicious_quarantined_within_3_fraction']:.3f}", f"{r['malicious_quarantined_fraction']:.3f}",
            f"{r['false_quarantine_fraction']:.3f}", f"{r['correct_ate_m']['p50']:.3f}",
            f"{r['liar_ate_m']['p50']:.3f}",
        ])  # fmt: skip
    combined = {
        "experiment": "selector",
        "trials": trials,
        "seed": seed,
        "cycles": list(range(1, cycles + 1)),
        "config": results[cases[0]]["config"],
        "cases": {c: {k: v for k, v in r.items() if k[0] != "_" and k != "config"} for c, r in results.items()},
        "weakest_case": weakest,
    }
    plot_selector(results, out / "selector.png")
    head = [f"selector, {trials} trials of {cycles} cycles, drift {combined['config']['drift']['source'] or drift}"]
    table = _table(
        ["case", "first@3", f"first@{cycles}", "first mean", "liar first", "liar q<=3", "liar q", "false q",
         "ATE m", "liar ATE m"], rows,
    )
    notes = [f"weakest case: {weakest} ({SELECTOR_CASES[weakest]})"]
    _write(out, "selector", combined, head + table + notes, as_json)


@eval_app.command("real")
def eval_real(
    gt: Path = typer.Argument(..., help="ground-truth trajectory (TUM, or EuRoC .csv)"),
    vio: Path = typer.Argument(..., help="the matching SLAM/VIO estimate"),
    seeds: int = typer.Option(20, min=1),
    out: Path = typer.Option(Path("out/eval"), help="folder for real-<gt>--<estimate>.json and .png"),
    gravity: bool = typer.Option(
        False, help="the two maps are gravity-aligned (random headings) and declare map.up; GT must have z up"
    ),
    time_offset: str = typer.Option("0", help=_OFFSET_HELP),
    every: int = typer.Option(10, min=1, help="a localization at every N-th paired pose"),
    after: int = typer.Option(10, min=1, help="report the error after 1..N answers in the second map"),
    vps_sigma_t: float = typer.Option(0.05, help="VPS position noise per axis, m"),
    vps_sigma_r: float = typer.Option(1.0, help="VPS rotation noise per axis, degrees"),
    as_json: bool = typer.Option(False, "--json", help=_JSON_HELP),
) -> None:
    """Stitching on a real trajectory split into two services with random frames."""
    from openflame.client.timing import estimate_time_offset, shift
    from openflame.client.trajectory import TrajectoryFormatError, read_trajectory

    from .evaluation import real_stitching
    from .plots import plot_real

    try:
        g, v = read_trajectory(gt), read_trajectory(vio)
    except TrajectoryFormatError as e:
        _fail(str(e))
        return
    estimated = None
    if time_offset == "auto":
        try:
            estimated = estimate_time_offset(g, v)
        except ValueError as e:
            _fail(f"--time-offset auto: {e}")
            return
        offset = estimated.offset_s
    else:
        try:
            offset = float(time_offset)
        except ValueError:
            _fail(f"--time-offset must be a number of seconds or 'auto', got {time_offset!r}")
            return
    v = shift(v, offset) if offset else v
    try:
        runs = [
            real_stitching(g, v, seed=s, gravity=gravity, every=every, after=after, vps_sigma_t=vps_sigma_t,
                           vps_sigma_r_deg=vps_sigma_r)
            for s in range(seeds)
        ]  # fmt: skip
    except ValueError as e:
        _fail(str(e))
        return
    n = min(len(r["translation_m"]) for r in runs)
    t = np.array([r["translation_m"][:n] for r in runs])
    a = np.array([r["rotation_deg"][:n] for r in runs])
    res = {
        "experiment": "real-stitching",
        "gt": str(gt),
        "vio": str(vio),
        "seeds": seeds,
        "gravity": gravity,
        "every": every,
        "vps_sigma_t_m": vps_sigma_t,
        "vps_sigma_r_deg": vps_sigma_r,
        "time_offset_s": offset,
        "time_offset_estimated": None if estimated is None else {
            "offset_s": estimated.offset_s, "residual_deg": estimated.residual_deg, "samples": estimated.samples
        },
        "localizations_in_a": runs[0]["localizations_in_a"],
        "after_answers_in_b": list(range(1, n + 1)),
        "translation_m_median": np.median(t, axis=0).tolist(),
        "translation_m_p95": np.percentile(t, 95, axis=0).tolist(),
        "rotation_deg_median": np.median(a, axis=0).tolist(),
        "rotation_deg_p95": np.percentile(a, 95, axis=0).tolist(),
    }  # fmt: skip
    name = f"real-{gt.stem}--{vio.stem}{'-gravity' if gravity else ''}"
    plot_real(res, out / f"{name}.png")
    how = "estimated" if estimated is not None else "given"
    head = [
        f"real stitching: {gt.name} vs {vio.name}, {seeds} seeds, {runs[0]['localizations_in_a']} answers in A, "
        f"time offset {offset * 1e3:+.1f} ms ({how})"
    ]
    rows = [
        [str(i + 1), f"{res['translation_m_median'][i]:.3f}", f"{res['translation_m_p95'][i]:.3f}",
         f"{res['rotation_deg_median'][i]:.2f}", f"{res['rotation_deg_p95'][i]:.2f}"]
        for i in range(n)
    ]  # fmt: skip
    _write(out, name, res, head + _table(["answers in B", "m p50", "m p95", "deg p50", "deg p95"], rows), as_json)
