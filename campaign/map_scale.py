"""The map-scale campaign: the same routes flown on the same DEM at several grid resolutions.

    python -m dualnav.campaign.map_scale --runs 30 --out campaigns/map-scale
    python -m dualnav.campaign.map_scale --routes lake-front --cells native,600 --runs 5 --out campaigns/pilot

For every route (a built-in mission or a TOML file) and every cell size (``native``: the DEM's own
grid; a number: ``--set map.cell_m=N``, area means when coarser, :mod:`terrain.resample`) it flies a
``dualnav-campaign`` of ``--runs`` runs for ``--policies`` (common random numbers, resumable,
each flight its own pair of processes), one after the other, then writes ``map-scale.json`` and
``map-scale.md``: per route and grid, each policy's flights, arrivals (in ``C`` and localised),
median final error, the ratio of the first policy's median to the second's, and the share of
control steps that fell back to ``α(x̂)``, with their causes.
"""

from __future__ import annotations

import argparse
import json
import logging
import shlex
import subprocess
import sys
from pathlib import Path

__all__ = ["DEFAULT_ROUTES", "DEFAULT_CELLS", "grid_label", "campaign_command", "scale_table", "main"]

log = logging.getLogger("dualnav.campaign.map_scale")

#: The routes: flat water beside real relief on the Jacksboro DEM (docs/map-scale.md).
DEFAULT_ROUTES = ("lake-front", "lake-ridge-west", "lake-ridge-east")
#: The grids: the DEM's own (3 arc-seconds, 92 m x 75 m), ~600 m and ~2 km cells.
DEFAULT_CELLS = ("native", "600", "2000")


def grid_label(cell: str) -> str:
    """``native`` or ``<cell> m``, for folder names and tables."""
    return "native" if cell == "native" else f"{float(cell):g} m"


def campaign_command(route: str, cell: str, runs: int, policies: str, out: Path, jobs: int | None) -> list[str]:
    """The ``dualnav-campaign`` command line of one route on one grid."""
    command = [sys.executable, "-m", "dualnav.campaign.cli", route, "--runs", str(runs), "--policies", policies,
               "--out", str(out)]
    if cell != "native":
        command += ["--set", f"map.cell_m={float(cell)!r}"]
    if jobs is not None:
        command += ["--jobs", str(jobs)]
    return command


def _median(entry: dict, key: str):
    return (entry.get(key) or {}).get("median")


def scale_table(results: dict, policies: list[str]) -> str:
    """Markdown: one row per route and grid (``results[route][grid] = campaign.json``)."""
    first, second = policies[0], policies[-1]
    header = ["route", "grid", *[f"{p} arrived" for p in policies], *[f"{p} final error median (m)" for p in policies],
              f"ratio {first}/{second}", *[f"{p} fallbacks" for p in policies]]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for route, grids in results.items():
        for grid, report in grids.items():
            per = report["per_policy"]
            medians = [_median(per[p], "final_error_m") for p in policies]
            ratio = (medians[0] / medians[-1]) if None not in (medians[0], medians[-1]) and medians[-1] else None
            cells = [f"`{route}`", grid]
            cells += [f"{per[p]['reached_target']}/{per[p]['runs']}" for p in policies]
            cells += ["–" if m is None else f"{m:.1f}" for m in medians]
            cells.append("–" if ratio is None else f"{ratio:.2f}")
            for p in policies:
                e = per[p]
                fraction = e.get("fallback_fraction")
                causes = ", ".join(f"{k} {v}" for k, v in (e.get("fallback_causes") or {}).items())
                cells.append(f"{e['fallbacks']} ({0.0 if fraction is None else 100 * fraction:.2f} %)"
                             + (f": {causes}" if causes else ""))
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m dualnav.campaign.map_scale", description=__doc__.split("\n\n")[0])
    parser.add_argument("--routes", default=",".join(DEFAULT_ROUTES), help="comma-separated missions")
    parser.add_argument("--cells", default=",".join(DEFAULT_CELLS), help="comma-separated cell sizes (m) or native")
    parser.add_argument("--policies", default="fisher-drift,lq", help="comma-separated; the ratio is first/last")
    parser.add_argument("--runs", type=int, default=30)
    parser.add_argument("--jobs", type=int, default=None, help="flights at once (default: the number of cores)")
    parser.add_argument("--out", type=Path, default=Path("campaigns/map-scale"))
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(levelname)s %(message)s")
    routes = [r for r in args.routes.split(",") if r]
    cells = [c for c in args.cells.split(",") if c]
    policies = [p for p in args.policies.split(",") if p]
    for cell in cells:
        if cell != "native":
            try:
                if float(cell) <= 0:
                    raise ValueError
            except ValueError:
                log.error("--cells: %r is not a positive number of metres or 'native'", cell)
                return 2
    results: dict = {}
    for i, route in enumerate(routes):
        for j, cell in enumerate(cells):
            out = args.out / route / grid_label(cell).replace(" ", "")
            command = campaign_command(route, cell, args.runs, ",".join(policies), out, args.jobs)
            log.info("[%d/%d] %s on the %s grid: %s", i * len(cells) + j + 1, len(routes) * len(cells), route,
                     grid_label(cell), shlex.join(command[2:]))
            finished = subprocess.run(command)
            if finished.returncode not in (0, 1):  # 1: some flights failed; the report still exists
                log.error("%s on the %s grid: the campaign stopped (exit %d)", route, grid_label(cell),
                          finished.returncode)
                return finished.returncode
            results.setdefault(route, {})[grid_label(cell)] = json.loads((out / "campaign.json").read_text())
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "map-scale.json").write_text(json.dumps(results, indent=1) + "\n")
    table = scale_table(results, policies)
    command_line = shlex.join(["python", "-m", "dualnav.campaign.map_scale",
                               *(argv if argv is not None else sys.argv[1:])])
    (args.out / "map-scale.md").write_text(f"Command: `{command_line}`\n\n{table}")
    log.info("map-scale report -> %s\n%s", args.out / "map-scale.md", table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
