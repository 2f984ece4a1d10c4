"""A ground station made of MAVSDK that flies a real flight, run as its own process by ``test_mavsdk_client.py``.

    python tests/integration/mavsdk_pilot.py PORT OUT.json

Listens on ``udpin://127.0.0.1:PORT`` for the vehicle's GCS output and, with MAVSDK's own plugins (action,
param, mission_raw, telemetry, mavlink_direct to see MISSION_ITEM_REACHED):

1. waits for the companion to have the vehicle in Offboard; ``arm()`` (the vehicle is armed in the air:
   success, nothing changes); ``disarm()`` in the air (refused);
2. ``hold()``: the vehicle holds, the companion stands by;
3. uploads a 3-waypoint mission 250 m legs north of where the vehicle's position estimate is, downloads it
   back, ``start_mission()``, and waits for MISSION_ITEM_REACHED 0, 1, 2 (the vehicle then holds);
4. sets ``COM_DISARM_LAND`` to -1 (only disarm when told), ``return_to_launch()``, waits for the landing,
   ``disarm()`` on the ground: success, and the flight ends.

Every step's outcome and the flight modes seen go to ``OUT.json``; it leaves with ``os._exit`` (MAVSDK's
native library is kept out of the test process: its destructor, run by a later garbage collection there,
aborted the interpreter).
"""

from __future__ import annotations

import json
import math
import os
import sys
import threading
import time


def main() -> None:
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.action.action import Action
    from mavsdk.plugins.mavlink_direct.mavlink_direct import MavlinkDirect
    from mavsdk.plugins.mission_raw.mission_raw import MissionItem, MissionRaw
    from mavsdk.plugins.param.param import Param
    from mavsdk.plugins.telemetry.telemetry import Telemetry

    port, out = int(sys.argv[1]), sys.argv[2]
    result: dict = {"steps": {}, "modes": [], "reached": [], "texts": []}
    lock = threading.Lock()

    def save_and_exit(code: int = 0) -> None:
        with lock, open(out, "w") as fh:
            json.dump(result, fh, indent=1)
        sys.stdout.flush()
        os._exit(code)

    def step(name, call):
        """Run one MAVSDK call; record "ok" or its error."""
        try:
            value = call()
            result["steps"][name] = "ok"
            return value
        except Exception as exc:  # MAVSDK raises its plugin's *Error with the result code
            result["steps"][name] = f"{type(exc).__name__}: {exc}"
            return None

    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
    system = sdk.first_autopilot(30.0)
    if system is None:
        result["error"] = "no autopilot"
        save_and_exit(1)
    telemetry, action, param = Telemetry(system), Action(system), Param(system)
    mission, direct = MissionRaw(system), MavlinkDirect(system)
    direct.subscribe_message("MISSION_ITEM_REACHED",
                             lambda m, _: result["reached"].append(json.loads(m.fields_json)["seq"]))
    direct.subscribe_message("STATUSTEXT",
                             lambda m, _: result["texts"].append([m.component_id, json.loads(m.fields_json)["text"]]))

    def watch_modes():
        while True:
            mode = telemetry.flight_mode().name
            with lock:
                if not result["modes"] or result["modes"][-1] != mode:
                    result["modes"].append(mode)
            time.sleep(0.1)

    threading.Thread(target=watch_modes, daemon=True).start()

    def wait_for(predicate, seconds, what):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if predicate():
                return True
            time.sleep(0.1)
        result["steps"][f"wait {what}"] = "timed out"
        return False

    if not wait_for(lambda: telemetry.flight_mode().name == "OFFBOARD", 30, "offboard"):
        save_and_exit(1)
    step("arm in the air", action.arm)
    step("disarm in the air", action.disarm)
    step("hold", action.hold)
    wait_for(lambda: telemetry.flight_mode().name == "HOLD", 10, "hold")
    if not wait_for(lambda: math.isfinite(telemetry.position().latitude_deg), 20, "position"):
        save_and_exit(1)
    here = telemetry.position()
    result["start_position"] = [here.latitude_deg, here.longitude_deg, here.absolute_altitude_m]
    metres_per_degree = 111_132.0
    items = []
    for seq in range(3):
        lat = here.latitude_deg + 250.0 * (seq + 1) / metres_per_degree
        items.append(MissionItem(seq=seq, frame=6,  # GLOBAL_RELATIVE_ALT_INT
                                 command=16, current=int(seq == 0), autocontinue=1,
                                 param1=0.0, param2=25.0, param3=0.0, param4=float("nan"),
                                 x=round(lat * 1e7), y=round(here.longitude_deg * 1e7),
                                 z=float(telemetry.position().relative_altitude_m), mission_type=0))
    step("upload mission", lambda: mission.upload_mission(items))
    if result["steps"]["upload mission"] != "ok":
        save_and_exit(1)
    downloaded = step("download mission", mission.download_mission)
    if downloaded is not None:
        result["downloaded"] = [[i.seq, i.command, i.x, i.y] for i in downloaded]
    step("start mission", mission.start_mission)
    if not wait_for(lambda: len(result["reached"]) >= 3, 120, "three items reached"):
        save_and_exit(1)
    wait_for(lambda: telemetry.flight_mode().name == "HOLD", 10, "hold after the mission")
    step("set COM_DISARM_LAND", lambda: param.set_param_float("COM_DISARM_LAND", -1.0))
    step("return to launch", action.return_to_launch)
    wait_for(lambda: telemetry.flight_mode().name == "RETURN_TO_LAUNCH", 10, "return")
    wait_for(lambda: telemetry.landed_state().name == "ON_GROUND", 180, "landing")
    step("disarm on the ground", action.disarm)
    wait_for(lambda: not telemetry.armed(), 10, "disarmed")
    result["armed_at_end"] = bool(telemetry.armed())
    save_and_exit(0)


if __name__ == "__main__":
    main()
