"""Benchmark issue 11's two ways of scaling out: the association on Dask tiles and runs added to a
stored adjustment (`adjust --add`), against the same work done in one process from scratch.

    .venv/bin/python scripts/bench_scale.py [--project P] [--tile-size 200] [--add 2]

Without --project the demo drive (configs/demo.toml, 2.3 M points) is simulated into
bench/out/scale/. Every case runs in a fresh process (its own peak RSS): calibrate in one
process and with --tiles (a local cluster of 2 worker processes), and a strip adjustment of all
runs against one of the first runs with the last --add runs added to it. Writes bench/scale.md.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import resource
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "out" / "scale"


def _case(kind: str, project: str, calibration: str | None, runs: list[str] | None,
          overrides: dict, out: str, queue) -> None:
    import graphcal

    t0 = time.perf_counter()
    loaded = graphcal.load_project(project, overrides)
    if kind == "calibrate":
        calib = graphcal.calibrate(loaded)
    else:
        calib = graphcal.adjust(loaded, calibration, add=runs)
    wall = time.perf_counter() - t0
    graphcal.write_outputs(calib, out)
    nodes = {r.name: calib.solution.estimate.nodes[r.group].tolist() for r in calib.problem.runs}
    sigma = {r.name: calib.solution.node_sigma[r.group].tolist() for r in calib.problem.runs}
    scanner = next(iter(calib.result.scanners.values()))
    queue.put({
        "wall_s": wall, "points": calib.result.n_points,
        "rss_main_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6,
        "rss_children_gb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1e6,
        "boresight_deg": list(map(float, scanner.boresight_rpy_deg)),
        "timings_s": calib.result.timings_s, "nodes": nodes, "node_sigma": sigma,
        "tiles": calib.result.settings.get("tiles"),
    })


def run_case(*args) -> dict:
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    p = ctx.Process(target=_case, args=(*args, queue))
    p.start()
    result = queue.get()
    p.join()
    return result


def project_with_runs(project: Path, keep: int) -> Path:
    """The project with only its first ``keep`` runs listed, beside it."""
    import tomllib

    data = tomllib.loads(project.read_text())
    runs = data["scanner"][0]["runs"]
    text = project.read_text()
    listed = "[" + ", ".join(f'"{r}"' for r in runs) + "]"
    assert listed in text, "runs must be one line of the project file"
    path = project.with_name(f"first_{keep}.toml")
    path.write_text(text.replace(listed, "[" + ", ".join(f'"{r}"' for r in runs[:keep]) + "]"))
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--project", type=Path)
    ap.add_argument("--tile-size", type=float, default=200.0)
    ap.add_argument("--add", type=int, default=2, help="runs added to the stored adjustment")
    args = ap.parse_args()
    project = args.project
    if project is None:
        import graphcal

        project = OUT / "demo" / "project.toml"
        if not project.exists():
            graphcal.simulate_drive(ROOT / "configs" / "demo.toml", project.parent)
    project = project.resolve()
    work = OUT / "runs"
    work.mkdir(parents=True, exist_ok=True)

    one = run_case("calibrate", str(project), None, None, {}, str(work / "one"))
    tiled = run_case("calibrate", str(project), None, None,
                     {"tiles": {"enabled": True, "size_m": args.tile_size, "workers": 2}},
                     str(work / "tiles"))
    import tomllib

    runs = tomllib.loads(project.read_text())["scanner"][0]["runs"]
    keep = len(runs) - args.add
    calibration = str(work / "one" / "calibration.json")
    first = run_case("adjust", str(project_with_runs(project, keep)), calibration, None, {},
                     str(work / "first"))
    added = run_case("adjust", str(project), str(work / "first" / "calibration.json"),
                     [str(project.parent / r) for r in runs[keep:]], {}, str(work / "added"))
    full = run_case("adjust", str(project), calibration, None, {}, str(work / "full"))

    diff = np.abs(np.subtract(tiled["boresight_deg"], one["boresight_deg"])).max()
    z = max(float(np.max(np.abs(np.subtract(added["nodes"][n], full["nodes"][n]))
                         / np.asarray(full["node_sigma"][n]))) for n in full["nodes"])
    lines = [
        "# Scaling out: Dask tiles and runs added to a stored adjustment",
        "",
        f"Drive: {project} ({one['points'] / 1e6:.2f} M points, {len(runs)} runs); "
        "every case in a fresh process on this machine (scripts/bench_scale.py).",
        "",
        "| case | wall [s] | association [s] | peak RSS main [GB] | largest child [GB] | note |",
        "|---|---:|---:|---:|---:|---|",
    ]

    def row(name: str, r: dict, note: str) -> str:
        assoc = r["timings_s"].get("patches", 0.0) + r["timings_s"].get("matching", 0.0)
        return (f"| {name} | {r['wall_s']:.1f} | {assoc:.1f} | {r['rss_main_gb']:.2f} | "
                f"{r['rss_children_gb']:.2f} | {note} |")

    lines += [
        row("calibrate, one process", one, ""),
        row(f"calibrate, --tiles ({args.tile_size:g} m)", tiled,
            f"{tiled['tiles']}; boresight {diff:.1e} deg from one process"),
        row(f"adjust the first {keep} runs", first, "the stored adjustment"),
        row(f"adjust --add the last {args.add}", added,
            f"reads {args.add} files; nodes within {z:.2f} sigma of the full solve"),
        row(f"adjust all {len(runs)} runs from scratch", full, "the reference"),
    ]
    text = "\n".join(lines) + "\n"
    (ROOT / "bench" / "scale.md").write_text(text)
    (OUT / "scale.json").write_text(json.dumps(
        {"one": one, "tiles": tiled, "first": first, "added": added, "full": full},
        default=float) + "\n")
    sys.stdout.write(text)


if __name__ == "__main__":
    main()
