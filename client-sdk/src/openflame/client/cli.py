"""``openflame discover`` and ``openflame eval stitching|selector|real``."""

from __future__ import annotations

import asyncio
import json
import os
import sys
from pathlib import Path

import typer

from .config import ConfigError, config_from_dict, load_config
from .policy import Policy


def _fail(msg: str, code: int = 2) -> None:
    typer.echo(f"openflame: {msg}", err=True)
    raise typer.Exit(code)


def discover(
    lat: float = typer.Option(..., help="GPS latitude, degrees"),
    lon: float = typer.Option(..., help="GPS longitude, degrees"),
    radius: float = typer.Option(30.0, help="accuracy radius, metres"),
    config: Path = typer.Option(None, help="client config JSON (registries, keys, resolver); see docs/app-guide.md"),
    apex: str = typer.Option(None, help="registry apex (instead of --config, with --keys)"),
    keys: Path = typer.Option(None, help="pinned key set JSON of the registry (with --apex)"),
    nameserver: list[str] = typer.Option([], help="DNS server IP (repeatable); default: the system's"),
    port: int = typer.Option(53, help="DNS server port"),
    discovery_url: str = typer.Option(None, help="registry HTTP discovery URL (fallback)"),
    allow_tld: list[str] = typer.Option([], help="only organizations under these TLDs (repeatable)"),
    deny_domain: list[str] = typer.Option([], help="never these domains (repeatable)"),
    state_dir: Path = typer.Option(None, help="where accepted manifest versions are kept"),
) -> None:
    """Discover and verify the services around a fix; prints JSON (services, and dropped ones with reasons)."""
    from .discovery import Discoverer

    try:
        if config is not None:
            cfg = load_config(config)
        elif apex and keys:
            raw = {
                "registries": [
                    {"apex": apex, "keys": json.loads(keys.read_text(encoding="utf-8")), "discovery_url": discovery_url}
                ],
                "resolver": {"nameservers": nameserver, "port": port},
            }
            if state_dir is not None:
                raw["state_dir"] = str(state_dir)
            cfg = config_from_dict(raw)
        else:
            _fail("give --config, or --apex with --keys")
            return
        policy = Policy(allowed_tlds=set(allow_tld) or None, denied_domains=set(deny_domain))
    except (ConfigError, OSError, ValueError) as e:
        _fail(str(e))
        return

    async def go() -> dict:
        async with Discoverer(cfg) as d:
            return (await d.discover(lat, lon, radius, policy)).to_json()

    try:
        out = asyncio.run(go())
    except ValueError as e:
        _fail(str(e))
        return
    json.dump(out, sys.stdout, indent=2)
    sys.stdout.write("\n")


eval_app = typer.Typer(help="The simulator's experiments (paper figures) and the real-trajectory stitching check.")


def _write(out: Path, name: str, result: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    clean = {k: v for k, v in result.items() if not k.startswith("_")}
    (out / f"{name}.json").write_text(json.dumps(clean, indent=2) + "\n", encoding="utf-8")
    typer.echo(json.dumps(clean))


#: Drift profiles ``--drift`` can fit: (ground truth, estimate) in ``shared/data/trajectories``.
DRIFT_SOURCES = {
    "v102": ("V102_groundtruth.csv", "V102.txt"),  # VIO on a micro aerial vehicle (EuRoC)
    "fr2_desk": ("fr2_desk_groundtruth.txt", "fr2_desk_ORB.txt"),  # hand-held RGB-D camera, ORB-SLAM
    "fr1_xyz": ("freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt"),  # hand-held, RGBD-SLAM
}


def _cfg(
    vps_sigma_t: float, vps_sigma_r: float, drift_name: str = "v102", maps: str = "random", half_life: float = 3.0
):
    from .evaluation import SimConfig
    from .simulator import DEFAULT_DRIFT, NO_DRIFT, fit_drift_profile
    from .trajectory import read_trajectory

    if maps not in ("random", "gravity"):
        _fail(f"--maps must be random or gravity, got {maps!r}")
    if drift_name == "none":
        return SimConfig(vps_sigma_t, vps_sigma_r, NO_DRIFT, maps, half_life)
    if drift_name not in DRIFT_SOURCES:
        _fail(f"--drift must be one of {', '.join([*DRIFT_SOURCES, 'none'])}, got {drift_name!r}")
    drift = DEFAULT_DRIFT
    root = Path(os.environ.get("OPENFLAME_SHARED", Path(__file__).resolve().parents[4].parent / "shared"))
    shared = root / "data" / "trajectories"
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
    "VIO drift model, fitted to a shared real trajectory against its ground truth: "
    "v102 (EuRoC VIO, the default), fr2_desk, fr1_xyz (hand-held SLAM), or none"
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
) -> None:
    """Stitching error vs number of localizations in the new map (paper Fig.: stitching)."""
    from .evaluation import run_stitching
    from .plots import plot_stitching

    r = run_stitching(trials, seed, cfg=_cfg(vps_sigma_t, vps_sigma_r, drift, maps, half_life))
    plot_stitching(r, out / "stitching.png")
    _write(out, "stitching", r)


@eval_app.command("selector")
def eval_selector(
    trials: int = typer.Option(1000, min=1),
    seed: int = typer.Option(0),
    out: Path = typer.Option(Path("out/eval"), help="folder for selector.json and selector.png"),
    vps_sigma_t: float = typer.Option(0.05),
    vps_sigma_r: float = typer.Option(1.0),
    drift: str = typer.Option("v102", help=_DRIFT_HELP),
    maps: str = typer.Option("random", help=_MAPS_HELP),
) -> None:
    """The correct service's mean rank vs localization cycles (paper Fig.: selector)."""
    from .evaluation import run_selector
    from .plots import plot_selector

    r = run_selector(trials, seed, cfg=_cfg(vps_sigma_t, vps_sigma_r, drift, maps))
    plot_selector(r, out / "selector.png")
    _write(out, "selector", r)


@eval_app.command("real")
def eval_real(
    gt: Path = typer.Argument(..., help="ground-truth trajectory (TUM, or EuRoC .csv)"),
    vio: Path = typer.Argument(..., help="the matching SLAM/VIO estimate"),
    seeds: int = typer.Option(20, min=1),
    out: Path = typer.Option(Path("out/eval")),
    gravity: bool = typer.Option(
        False, help="the two maps are gravity-aligned (random headings) and declare map.up; GT must have z up"
    ),
) -> None:
    """Stitching on a real trajectory split into two services with random frames."""
    import numpy as np

    from .evaluation import real_stitching
    from .trajectory import TrajectoryFormatError, read_trajectory

    try:
        g, v = read_trajectory(gt), read_trajectory(vio)
    except TrajectoryFormatError as e:
        _fail(str(e))
        return
    runs = [real_stitching(g, v, seed=s, gravity=gravity) for s in range(seeds)]
    t = np.array([r["translation_m"] for r in runs])
    a = np.array([r["rotation_deg"] for r in runs])
    res = {
        "experiment": "real-stitching",
        "gt": str(gt),
        "vio": str(vio),
        "seeds": seeds,
        "gravity": gravity,
        "after_answers_in_b": list(range(1, t.shape[1] + 1)),
        "translation_m_median": np.median(t, axis=0).tolist(),
        "translation_m_p95": np.percentile(t, 95, axis=0).tolist(),
        "rotation_deg_median": np.median(a, axis=0).tolist(),
        "rotation_deg_p95": np.percentile(a, 95, axis=0).tolist(),
    }
    _write(out, f"real-{g.name}{'-gravity' if gravity else ''}", res)
