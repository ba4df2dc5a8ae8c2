#!/usr/bin/env python3
"""Write the shipped real-vehicle DBCs, can-dbc/vehicles/*.dbc: opendbc's
DBC of the car (MIT licence, copied whole, as the opendbc package ships or
generates it) followed by statedrive's gateway messages, the three a real
integration adds on a bus of its own (the navigation command the runtime
reads, the drive command and status it writes), and the cycle times of the
car's messages that the mapping reads, from opendbc's safety code's RX
checks (its DBCs give none).

    $(scripts/setup-python.sh)/bin/python scripts/vehicle-dbcs.py [--check]

--check writes nothing and exits 1 if a shipped file differs from what this
writes (tests/test_opendbc.py runs it).
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

import opendbc
from opendbc import get_generated_dbcs

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "can-dbc" / "vehicles"

GATEWAY = """
CM_ "statedrive's gateway messages start here: not the car's own. A real integration puts them on a bus between the runtime and a safety gateway, which turns the drive command into the car's actuator messages.";
BO_ {nav} STATEDRIVE_NAV: 3 NAVIGATION
 SG_ CHECKSUM : 0|8@1+ (1,0) [0|255] "" STATEDRIVE
 SG_ COUNTER : 8|4@1+ (1,0) [0|15] "" STATEDRIVE
 SG_ COMMAND : 16|8@1+ (1,0) [2|5] "" STATEDRIVE

BO_ {drive} STATEDRIVE_DRIVE: 8 STATEDRIVE
 SG_ CHECKSUM : 0|8@1+ (1,0) [0|255] "" GATEWAY
 SG_ COUNTER : 8|4@1+ (1,0) [0|15] "" GATEWAY
 SG_ ENGAGED : 12|1@1+ (1,0) [0|1] "" GATEWAY
 SG_ STOP_TRAFFIC_LIGHT : 13|1@1+ (1,0) [0|1] "" GATEWAY
 SG_ STOP_PEDESTRIAN : 14|1@1+ (1,0) [0|1] "" GATEWAY
 SG_ STOP_VEHICLE : 15|1@1+ (1,0) [0|1] "" GATEWAY
 SG_ STEER : 16|16@1- (0.0001,0) [-1|1] "" GATEWAY
 SG_ THROTTLE : 32|16@1+ (0.0001,0) [0|1] "" GATEWAY
 SG_ BRAKE : 48|16@1+ (0.0001,0) [0|1] "" GATEWAY

BO_ {status} STATEDRIVE_STATUS: 8 STATEDRIVE
 SG_ CHECKSUM : 0|8@1+ (1,0) [0|255] "" GATEWAY
 SG_ COUNTER : 8|4@1+ (1,0) [0|15] "" GATEWAY
 SG_ GUARD_STATE : 12|4@1+ (1,0) [0|3] "" GATEWAY
 SG_ FAULTS : 16|16@1+ (1,0) [0|65535] "" GATEWAY
 SG_ TICK_LATENCY : 32|16@1+ (0.01,0) [0|655.35] "ms" GATEWAY
 SG_ DEADLINE_MISSES : 48|16@1+ (1,0) [0|65535] "" GATEWAY

BA_DEF_ BO_ "GenMsgCycleTime" INT 0 65535;
BA_ "GenMsgCycleTime" BO_ {nav} 100;
BA_ "GenMsgCycleTime" BO_ {drive} 50;
BA_ "GenMsgCycleTime" BO_ {status} 100;
"""

# (output, opendbc DBC, gateway IDs, {car message ID: cycle ms} from opendbc's
# safety RX checks: safety/modes/toyota.h, volkswagen_mqb.h)
CARS = [
    ("toyota_nodsu_pt.dbc", "toyota_nodsu_pt_generated", (0x6F0, 0x6F1, 0x6F2), {0x260: 20, 0x1D2: 30, 0x226: 25}),
    ("vw_mqb.dbc", "vw_mqb", (0x6F0, 0x6F1, 0x6F2), {0x09F: 10, 0x106: 20, 0x121: 20, 0x12B: 30}),
]


def source(name: str) -> str:
    generated = get_generated_dbcs()
    if name in generated:
        return generated[name]
    return (Path(opendbc.DBC_PATH) / f"{name}.dbc").read_text()


def build(name: str, ids: tuple[int, int, int], cycles: dict[int, int]) -> str:
    car = source(name)
    used = {int(m) for m in re.findall(r"(?m)^BO_ (\d+) ", car)}
    clash = used & set(ids)
    if clash:
        raise SystemExit(f"{name}: gateway IDs {sorted(map(hex, clash))} are the car's")
    missing = set(cycles) - used
    if missing:
        raise SystemExit(f"{name}: no messages {sorted(map(hex, missing))}")
    if "GenMsgCycleTime" in car:
        raise SystemExit(f"{name}: already gives cycle times; merge them instead")
    head = (
        f'CM_ "{name} from opendbc {getattr(opendbc, "__version__", "")} (github.com/commaai/opendbc, MIT licence), '
        "copied whole, then statedrive's gateway messages and the cycle times of the messages its mapping reads "
        '(opendbc safety RX checks). Written by scripts/vehicle-dbcs.py: do not edit.";\n'
    )
    gateway = GATEWAY.format(nav=ids[0], drive=ids[1], status=ids[2])
    cycle_lines = "".join(f'BA_ "GenMsgCycleTime" BO_ {i} {ms};\n' for i, ms in sorted(cycles.items()))
    return head + car.rstrip("\n") + "\n" + gateway + cycle_lines


def main(argv: list[str]) -> int:
    check = "--check" in argv[1:]
    bad = []
    for out, name, ids, cycles in CARS:
        text = build(name, ids, cycles)
        path = OUT / out
        if check:
            if not path.exists() or path.read_text() != text:
                bad.append(str(path))
        else:
            path.write_text(text)
            print(f"wrote {path.relative_to(ROOT)} ({len(text)} bytes)")
    if bad:
        print("differ from what scripts/vehicle-dbcs.py writes: " + ", ".join(bad), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
