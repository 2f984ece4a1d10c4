"""``dualnav-campaign``: fly a Monte Carlo campaign and write its report.

    dualnav-campaign                                   # detour, 30 runs, lq,fisher-distance,fisher-drift
    dualnav-campaign detour --runs 2 --out campaigns/smoke --jobs 2
    dualnav-campaign --report-only --out campaigns/detour   # rebuild campaign.json and the PNGs

Running it again with the same ``--out`` resumes: complete flights are kept, failed or missing ones
are flown. Ctrl-C stops every flight in the air; what is complete stays complete.
"""

from __future__ import annotations

import argparse
import json
import logging
import shlex
import sys
from pathlib import Path

__all__ = ["add_arguments", "run", "DEFAULT_POLICIES"]

log = logging.getLogger("dualnav.campaign")

DEFAULT_POLICIES = "lq,fisher-distance,fisher-drift"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("mission", nargs="?", default="detour",
                        help="built-in mission name or TOML file (default: detour)")
    parser.add_argument("--runs", type=int, help="Monte Carlo runs per policy (default: 30; with --report-only, "
                                                 "what the folder holds)")
    parser.add_argument("--policies", help=f"comma-separated policies (default: {DEFAULT_POLICIES}; with "
                                           "--report-only, what the folder holds)")
    parser.add_argument("--out", type=Path, help="campaign folder (default: campaigns/MISSION)")
    parser.add_argument("--jobs", type=int, help="flights at once (default: the number of cores)")
    parser.add_argument("--seed", type=int, help="seed of run 0 (run j uses seed + j; default: the mission's)")
    parser.add_argument("--time-limit", type=float, metavar="S", help="override the mission time limit")
    parser.add_argument("--flight-plots", action="store_true", help="also write every flight's own PNGs")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", dest="settings",
                        help="set any mission key for every flight (a TOML value), e.g. --set map.cell_m=600")
    parser.add_argument("--report-only", action="store_true", help="fly nothing; rebuild the report from --out")
    parser.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                        help="run the flights as tasks on this Dask distributed scheduler (default: a local pool "
                             "of --jobs processes); needs the 'cluster' extra (pip install '.[cluster]')")


def _command_line(args) -> str:
    parts = ["dualnav-campaign", str(args.mission), "--runs", str(args.runs), "--policies", args.policies]
    for flag, value in (("--seed", args.seed), ("--time-limit", args.time_limit)):
        if value is not None:
            parts += [flag, str(value)]
    for setting in getattr(args, "settings", []):
        parts += ["--set", setting]
    return shlex.join(parts)


def _terminate_like_interrupt(signum, frame):  # noqa: ARG001
    raise KeyboardInterrupt


def run(args) -> int:
    """Fly (or resume) the campaign, then write ``campaign.json`` and the PNGs; 0 on success, 2 on a
    user error, 1 when some flights failed (the report is written all the same). SIGTERM stops it like
    Ctrl-C: the flights in the air are stopped, complete ones are kept."""
    import signal

    signal.signal(signal.SIGTERM, _terminate_like_interrupt)
    from dualnav.campaign.campaign_runner import run_campaign
    from dualnav.campaign.flights import CampaignError, campaign_shape, parse_policies, plan_tasks
    from dualnav.campaign.plots import pick_showcase_run, plot_final_errors, plot_rmse, plot_run_trajectories
    from dualnav.campaign.report import build_report, markdown_table
    from dualnav.missions import MissionError, load_mission, with_settings
    from dualnav.missions.filter_memory import available_memory_bytes, check_filter_memory
    from dualnav.missions.output_folder import prepare_output_folder
    from dualnav.missions.preflight import check_flight_plan
    from dualnav.terrain import TerrainError, load_map

    try:
        mission = with_settings(load_mission(args.mission), args.settings).with_overrides(
            seed=args.seed, time_limit_s=args.time_limit)
        out = args.out or Path("campaigns") / mission.name
        if args.report_only and (args.runs is None or args.policies is None):
            found_runs, found_policies = campaign_shape(out)
            args.runs = args.runs if args.runs is not None else found_runs
            args.policies = args.policies if args.policies is not None else ",".join(found_policies)
        args.runs = 30 if args.runs is None else args.runs
        args.policies = DEFAULT_POLICIES if args.policies is None else args.policies
        policies = parse_policies(args.policies)
        terrain = load_map(mission.resolve_map_path())
        if not args.report_only:  # every flight would fail the same checks in its own dualnav-sim fly
            check_flight_plan(mission.for_campaign_run(mission.seed, policies[0]), terrain)
            if args.scheduler is None:
                check_filter_memory(mission.filter, available_memory_bytes(), mission.source)
            prepare_output_folder(out)
        if args.scheduler is not None:
            try:
                import distributed  # noqa: F401
            except ImportError:
                raise CampaignError("--scheduler needs Dask: pip install 'dualnav[cluster]' (or dask[distributed])") \
                    from None
        if args.jobs is not None and args.jobs < 1:
            raise CampaignError(f"--jobs: must be at least 1 (got {args.jobs})")
        if args.report_only:
            if not (out / "campaign.toml").exists():
                raise CampaignError(f"--report-only: no campaign in {out} (campaign.toml missing)")
            mission = load_mission(str(out / "campaign.toml"))
            results = None
        else:
            results = run_campaign(mission, out, args.runs, policies, jobs=args.jobs, plots=args.flight_plots,
                                   scheduler=args.scheduler)
        tasks = plan_tasks(out, args.runs, policies, mission.seed)
        report, series = build_report(mission, terrain, tasks, args.runs, policies, command=_command_line(args))
    except (MissionError, TerrainError, CampaignError, OSError) as exc:
        log.error("%s", exc)
        return 2
    except KeyboardInterrupt:
        log.error("interrupted; complete flights are kept in the campaign folder, run the same command to resume")
        return 130
    (out / "campaign.json").write_text(json.dumps(report, indent=2) + "\n")
    (out / "campaign.md").write_text(f"Command: `{report['command']}`\n\n" + markdown_table(report))
    title = f"{mission.name}: {args.runs} runs, common random numbers"
    plot_rmse(out / "rmse.png", series, policies, title=f"{title}: horizontal RMSE")
    plot_final_errors(out / "errors.png", series, policies, title=f"{title}: final estimation error")
    showcase = "fisher-drift" if "fisher-drift" in policies else policies[0]
    pair = [showcase] + (["lq"] if "lq" in policies and showcase != "lq" else [])
    run_index = pick_showcase_run(series, showcase, pair[-1])
    if run_index is not None:
        plot_run_trajectories(out / "trajectory.png", terrain, mission, series, run_index, pair)
    _log_table(report, out)
    failed = sum(entry["failed"] for entry in report["per_policy"].values())
    if results is not None and failed:
        log.warning("%d flights failed (see failed.json in their folders); run the same command to retry them", failed)
        return 1
    return 0


def _log_table(report: dict, out: Path) -> None:
    header = f"{'policy':<16}{'done':>6}{'arrived':>9}{'crash':>7}{'final err med':>15}{'p90':>9}{'t->C med':>10}" \
             f"{'t->loc med':>11}{'fallback %':>12}{'solve med':>11}{'p95 ms':>8}"
    lines = [header]
    for policy, e in report["per_policy"].items():
        solve = e["solve_time_ms"] or {}
        fmt = lambda v, spec: format(v, spec) if v is not None else "-"  # noqa: E731
        lines.append(f"{policy:<16}{e['completed']:>6}{e['reached_target']:>9}{e['crashes']:>7}"
                     f"{fmt(e['final_error_m']['median'], '15.1f')}{fmt(e['final_error_m']['p90'], '9.1f')}"
                     f"{fmt(e['time_to_target_s']['median'], '10.0f')}"
                     f"{fmt((e.get('time_to_localised_s') or {}).get('median'), '11.0f')}"
                     f"{fmt(None if e['fallback_fraction'] is None else 100 * e['fallback_fraction'], '12.2f')}"
                     f"{fmt(solve.get('median'), '11.1f')}{fmt(solve.get('p95'), '8.1f')}")
    log.info("campaign report -> %s\n%s", out / "campaign.json", "\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    """``dualnav-campaign``: fly a Monte Carlo campaign and write its report."""
    parser = argparse.ArgumentParser(
        prog="dualnav-campaign",
        description="Fly a Monte Carlo campaign: every (run, policy) pair is its own SITL flight (a dualnav-sim "
                    "process) with common random numbers across policies; resumable; writes campaign.json, "
                    "campaign.md, rmse.png, trajectory.png, errors.png.")
    add_arguments(parser)
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(levelname)s %(message)s")
    logging.raiseExceptions = False  # a log line that cannot be written is lost, not a traceback
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
