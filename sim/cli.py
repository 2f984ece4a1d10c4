"""``dualnav-sim``: the vehicle side and the mission runner.

    dualnav-sim fly                          # the default mission (detour map, fisher-drift policy)
    dualnav-sim fly jacksboro --out runs/j1 --seed 3
    dualnav-sim fly missions/my.toml --realtime 1 --gcs udpout:127.0.0.1:14550
    dualnav-sim missions                     # list the built-in missions
    dualnav-campaign --runs 30 --jobs 2      # Monte Carlo campaign of lq, fisher-distance, fisher-drift

User errors (a bad mission, a missing map, a busy port, a companion that never connects) print one
line and exit with status 2; the logs written so far stay in the output folder. Before anything flies:
the flight plan against the map (:mod:`missions.preflight`), the filter's memory
(:mod:`missions.filter_memory`, unless the companion is external), ``--port`` and ``--gcs``
(:mod:`link.connection_url`) and the output folder (:mod:`missions.output_folder`). A flight whose
companion died during it exits with status 1 after its companion's last error line; SIGTERM and
SIGINT end a flight with ``"end_reason": "interrupted"`` in its summary and status 130.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from dualnav.missions import MissionError, builtin_missions, load_mission, with_fault_settings, with_settings
from dualnav.missions import POLICY_NAMES

log = logging.getLogger("dualnav.sim")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dualnav-sim", description="dualnav SITL vehicle and mission runner")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)
    fly = sub.add_parser("fly", help="fly one mission headless and write logs, a summary and plots")
    fly.add_argument("mission", nargs="?", default="detour",
                     help="built-in mission name or TOML file (default: detour)")
    fly.add_argument("--out", type=Path, help="output folder (default: flights/MISSION-POLICY-sSEED)")
    fly.add_argument("--seed", type=int, help="override the mission seed")
    fly.add_argument("--policy", choices=POLICY_NAMES, help="override the mission policy")
    pace = fly.add_mutually_exclusive_group()
    pace.add_argument("--realtime", type=float, metavar="FACTOR",
                      help="fly in real time at this speed factor instead of lockstep")
    pace.add_argument("--max-speed", type=float, metavar="FACTOR",
                      help="lockstep, but never faster than this speed factor (watch it from a ground station)")
    fly.add_argument("--time-limit", type=float, metavar="S", help="override the mission time limit")
    fly.add_argument("--gcs", metavar="URL", help="GCS output, e.g. udpout:127.0.0.1:14550 (MAVProxy, QGC)")
    fly.add_argument("--external-companion", action="store_true",
                     help="do not spawn the companion; wait for one to connect (use --port)")
    fly.add_argument("--port", type=int, help="UDP port on 127.0.0.1 for the companion, 0..65535 (default: the "
                                              "mission's link.port; 0: any free)")
    fly.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    fly.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", dest="settings",
                     help="set any mission key (a TOML value), e.g. --set policy.horizon=8 --set "
                          "target.localised_2sigma_m=30; repeatable")
    faults = fly.add_argument_group("link faults and security (docs/robustness.md; [link.faults] in docs/missions.md)")
    faults.add_argument("--loss", type=float, metavar="PCT", help="independent packet loss, both directions")
    faults.add_argument("--latency", type=float, metavar="MS", help="one-way latency, both directions")
    faults.add_argument("--jitter", type=float, metavar="MS", help="latency jitter (uniform ±), both directions")
    faults.add_argument("--outage", action="append", default=[], metavar="START:DURATION",
                        help="cut the link both ways for DURATION s at sim time START (repeatable)")
    faults.add_argument("--kill-companion-at", action="append", type=float, default=[], metavar="S",
                        help="kill the companion process at this sim time; it is restarted (repeatable)")
    faults.add_argument("--fault", action="append", default=[], metavar="KEY=VALUE",
                        help="any [link.faults] setting, e.g. burst_loss_pct=5, to_vehicle.duplicate_pct=10")
    faults.add_argument("--signing-key-file", metavar="FILE",
                        help="sign the vehicle-companion link (MAVLink 2): a 32-byte key, 64 hex digits, "
                             "or a passphrase (SHA-256, as MAVProxy)")
    sub.add_parser("missions", help="list the built-in missions")
    return parser


def fault_settings(args) -> list[str]:
    """The fault options of ``fly`` as ``[link.faults]`` settings (``KEY=VALUE``), in order."""
    settings = []
    for key, value in (("loss_pct", args.loss), ("latency_ms", args.latency), ("jitter_ms", args.jitter)):
        if value is not None:
            settings.append(f"{key}={value!r}")
    outages = []
    for item in args.outage:
        start, sep, duration = item.partition(":")
        try:
            outages.append([float(start), float(duration)])
        except ValueError:
            raise MissionError(f"--outage {item!r}: expected START:DURATION in seconds, e.g. 60:5") from None
    if outages:
        settings.append(f"outages={outages!r}")
    if args.kill_companion_at:
        settings.append(f"companion_kill_at_s={[float(t) for t in args.kill_companion_at]!r}")
    return settings + list(args.fault)


def check_link_options(args) -> None:
    """``--port`` in 0..65535 (0: any free port) and a ``--gcs`` URL that is well formed and resolves;
    raises :class:`link.connection_url.ConnectionUrlError` (one line naming the option)."""
    from dualnav.link.connection_url import check_port, check_reachable, parse_connection_url

    if args.port is not None:
        check_port(args.port, f"--port {args.port}", allow_any=True)
    if args.gcs is not None:
        check_reachable(parse_connection_url(args.gcs, "--gcs", schemes=("udpout", "udpin")), "--gcs")


def _terminate_like_interrupt(signum, frame):  # noqa: ARG001
    raise KeyboardInterrupt


def _fly(args) -> int:
    import signal

    signal.signal(signal.SIGTERM, _terminate_like_interrupt)  # stop the companion, flush the logs
    from dualnav.missions.filter_memory import available_memory_bytes, check_filter_memory
    from dualnav.missions.output_folder import prepare_output_folder
    from dualnav.missions.preflight import check_flight_plan
    from dualnav.sim.runner import FlightError, fly
    from dualnav.terrain import TerrainError, load_map

    try:
        realtime = args.realtime is not None
        mission = load_mission(args.mission).with_overrides(
            seed=args.seed, policy__name=args.policy, time_limit_s=args.time_limit,
            sim__mode="realtime" if realtime else None, sim__realtime_factor=args.realtime,
            sim__lockstep_max_speed=args.max_speed)
        mission = with_fault_settings(with_settings(mission, args.settings), fault_settings(args))
        if args.signing_key_file:
            mission = mission.with_overrides(link__signing_key_file=str(Path(args.signing_key_file).resolve()))
        check_link_options(args)
        out = prepare_output_folder(
            args.out or Path("flights") / f"{mission.name}-{mission.policy.name}-s{mission.seed}")
        terrain = load_map(mission.resolve_map_path())
        check_flight_plan(mission, terrain)
        if not args.external_companion:  # the companion spawned here allocates its filter on this machine
            check_filter_memory(mission.filter, available_memory_bytes(), mission.source)
        summary = fly(mission, out, terrain, gcs_url=args.gcs, external_companion=args.external_companion,
                      port=args.port, plots=not args.no_plots)
    except (MissionError, TerrainError, FlightError, OSError, ValueError) as exc:
        log.error("%s", exc)
        return 2
    except KeyboardInterrupt:
        log.error("interrupted; logs so far are in the output folder")
        return 130
    keys = ("end_reason", "reached_target", "crashed", "sim_time_s", "wall_time_s", "realtime_factor",
            "final_horizontal_error_m", "horizontal_rmse_m", "final_miss_distance_m", "failsafes")
    log.info("flight done -> %s\n%s", out, json.dumps({k: summary[k] for k in keys}, indent=2))
    failed = summary["log_write_failures"]
    if failed["sim"] or failed["companion"]:
        log.warning("log writes failed during the flight (it flew on): %s",
                    ", ".join([f"{name} {n}" for name, n in failed["sim"].items()]
                              + ([f"companion {failed['companion']}"] if failed["companion"] else [])))
    died = summary.get("companion_died")
    if died:
        log.error("the companion exited with status %s at t=%.1f s%s", died["status"], died["t_s"],
                  f": {died['last_error']}" if died["last_error"] else "")
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(message)s", datefmt="%H:%M:%S")
    logging.raiseExceptions = False  # a log line that cannot be written is lost, not a traceback
    if args.command == "missions":
        for name in builtin_missions():
            m = load_mission(name)
            log.info("%-12s %s", name, m.description)
        return 0
    return _fly(args)


if __name__ == "__main__":
    sys.exit(main())
