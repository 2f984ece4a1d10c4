"""``dualnav-companion``: the companion-computer service.

    dualnav-companion --mission missions/detour.toml --connect udpout:127.0.0.1:14600

It runs the particle filter and the chosen policy against any MAVLink vehicle that follows the
contract (docs/contract.md) and sends acceleration setpoints back. User errors (a bad mission, a
missing map, a connection that cannot be opened) print one line and exit with status 2; the URL
(:mod:`link.connection_url`), the log folder and the filter's memory (:mod:`missions.filter_memory`)
are checked before the link is opened or the filter allocated.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from pathlib import Path

from dualnav.missions import MissionError, load_mission
from dualnav.missions import POLICY_NAMES, SOLVE_BUDGETS

log = logging.getLogger("dualnav.companion")

LOG_FORMAT = "%(asctime)s companion %(levelname)s %(message)s"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dualnav-companion", description=__doc__.split("\n\n")[0])
    parser.add_argument("--mission", required=True, help="mission TOML file or built-in name (detour, jacksboro)")
    parser.add_argument("--connect", required=True,
                        help="MAVLink URL of the vehicle (pymavlink syntax): udpout:HOST:PORT, udpin:HOST:PORT, "
                             "tcp:HOST:PORT, tcpin:HOST:PORT, or a serial device /dev/ttyUSB0[,BAUD] "
                             "(default 115200 baud)")
    parser.add_argument("--seed", type=int, help="override the mission seed")
    parser.add_argument("--policy", choices=POLICY_NAMES, help="override the mission policy")
    parser.add_argument("--solve-budget", choices=SOLVE_BUDGETS,
                        help="MPC solve budget: wall (policy.solve_deadline_s of wall time), iterations (Ipopt's "
                             "iteration limit only: load-independent), auto (iterations in lockstep; the default)")
    parser.add_argument("--log-dir", type=Path, help="write the log and particle snapshots here")
    parser.add_argument("--signing-key-file", type=Path,
                        help="sign the link (MAVLink 2) with this key: 32 bytes, 64 hex digits or a passphrase "
                             "(default: the mission's link.signing_key_file)")
    parser.add_argument("--resume", action="store_true",
                        help="restart after a crash: re-initialise the filter from LOG_DIR/checkpoint.npz "
                             "(else from the prior widened by the elapsed time)")
    parser.add_argument("--idle-timeout", type=float, default=None,
                        help="stop after this many wall seconds without vehicle traffic (default: never)")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, stream=sys.stderr, format=LOG_FORMAT)
    logging.raiseExceptions = False  # a log line that cannot be written (full disk) is lost, not a traceback
    from dualnav.link.connection_url import check_reachable, parse_connection_url
    from dualnav.missions.filter_memory import available_memory_bytes, check_filter_memory
    from dualnav.missions.output_folder import prepare_output_folder

    try:  # what can be checked before the heavy imports and before anything is allocated or opened
        connect = parse_connection_url(args.connect, "--connect")
        if args.log_dir is not None:
            prepare_output_folder(args.log_dir, "--log-dir")
            logging.getLogger().addHandler(_log_file_handler(args.log_dir / "companion.log", append=args.resume))
        mission = load_mission(args.mission).with_overrides(seed=args.seed, policy__name=args.policy,
                                                                  policy__solve_budget=args.solve_budget)
        check_filter_memory(mission.filter, available_memory_bytes(), mission.source)
        check_reachable(connect, "--connect")
    except (MissionError, ValueError, OSError) as exc:
        log.error("%s", exc)
        return 2
    # Heavy imports after argument parsing so that --help is fast.
    one_thread_per_pool()  # numpy's BLAS, now loaded by the mission's imports
    from dualnav.companion.mavlink_io import CompanionLink
    from dualnav.companion.service import CompanionService
    from dualnav.companion.startup import StartupAnnouncer
    from dualnav.link.log_files import WriteFailures
    from dualnav.link.signing import key_fingerprint, load_signing_key
    from dualnav.link.signing_state import SigningStateFile
    from dualnav.link.tlog import TlogWriter
    from dualnav.terrain import TerrainError, load_map

    tlog = link = None
    write_failures = WriteFailures(log)
    try:
        key_path = args.signing_key_file or mission.resolve_signing_key_path()
        key = None if key_path is None else load_signing_key(key_path)
        lk = mission.link
        if args.log_dir is not None:
            tlog = TlogWriter(args.log_dir / "companion.tlog", append=args.resume, failures=write_failures)
        link = CompanionLink(connect.pymavlink_device, lk.companion_system_id, lk.companion_component_id,
                             vehicle_ids=(lk.vehicle_system_id, lk.vehicle_component_id), tlog=tlog,
                             baud=connect.baud)
        if key is not None and key_path is not None:  # (the key came from key_path)
            link.enable_signing(key, state=SigningStateFile(key_path))
            log.info("MAVLink 2 signing on (key id %s)", key_fingerprint(key))
        # The map and the solver can take seconds on a full-size DEM: heart-beat (MAV_STATE_BOOT) meanwhile and
        # say what is being done, so that the vehicle tells a slow start from a dead link.
        with StartupAnnouncer(link) as announce:
            announce.say(f"loading map {mission.map.spec}")
            terrain = load_map(mission.resolve_map_path())
            rows, cols = terrain.elevation_m.shape
            # Compile the filter's numba kernels now (the first start after an install, seconds; later starts load
            # numba's cache), so that the first reading never waits for a compile under the lockstep timeout.
            announce.say("compiling particle-filter kernels")
            from dualnav.companion.filter_kernels import warm_up
            warm_up(terrain)
            policy = args.policy or mission.policy.name
            announce.say(f"building {policy} for a {rows}x{cols} map")
            service = CompanionService(mission, terrain, link, log_dir=args.log_dir, resume=args.resume,
                                       write_failures=write_failures)
    except (MissionError, TerrainError, ConnectionError, ValueError, OSError) as exc:
        log.error("%s", exc)
        if link is not None:
            link.close()  # also saves the signing state: the heartbeats it sent while starting up count
        if tlog is not None:
            tlog.close()
        return 2
    one_thread_per_pool()  # and any pool the map, the solver or the kernels loaded since
    signal.signal(signal.SIGTERM, lambda *_: service.stop())
    signal.signal(signal.SIGINT, lambda *_: service.stop())
    log.info("companion up: mission %s, policy %s, %d particles (filter on %d thread%s), link %s", mission.name,
             service.policy.name, mission.filter.n_particles, mission.filter.threads,
             "" if mission.filter.threads == 1 else "s", args.connect)
    try:
        service.run(idle_timeout_s=args.idle_timeout)
    finally:
        link.close()
        if tlog is not None:
            tlog.close()
    return 0


def one_thread_per_pool() -> None:
    """Limit every native thread pool loaded in the process (numpy's OpenBLAS, OpenMP) to one thread.

    The companion's work is single-threaded by design (a companion computer shares its cores), and its BLAS
    calls are small: a second OpenBLAS thread does nothing useful but spins between calls. Measured on
    jacksboro at ``--realtime 1`` (alpha, 25 s): the companion took a median 107 % of a core per control
    period with numpy's default two threads, 12 % with one (``OPENBLAS_NUM_THREADS=1``): the idle worker
    span a whole core. One thread also loads a large map faster (docs/results.md, start-up). The limit
    applies to the pools loaded when it is called (threadpoolctl), so the CLI calls it after the imports and
    again once the service is built."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1)


def _log_file_handler(path: Path, append: bool) -> logging.Handler:
    """The ``companion.log`` handler, with the stderr handler's format."""
    handler = logging.FileHandler(path, mode="a" if append else "w")
    handler.setFormatter(logging.Formatter(LOG_FORMAT))
    return handler


if __name__ == "__main__":
    sys.exit(main())
