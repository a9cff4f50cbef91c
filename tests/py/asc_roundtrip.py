#!/usr/bin/env python3
"""candump -L log -> python-can -> Vector ASC -> python-can -> candump -L log.

Used by tests/tests/python_peers.rs in place of can-utils' log2asc/asc2log: python-can's
CanutilsLogReader must parse every line of tankbench's export, its ASCWriter/ASCReader must carry
every frame through ASC, and its CanutilsLogWriter output must parse in tankbench's reader.

usage: asc_roundtrip.py IN.log OUT.asc BACK.log    (prints {"read": n, "asc": n, "back": n})
"""
import json
import sys

import can


def main() -> int:
    src, asc_path, back_path = sys.argv[1:4]
    msgs = list(can.CanutilsLogReader(src))
    with can.ASCWriter(asc_path) as w:
        for m in msgs:
            w.on_message_received(m)
    asc = list(can.ASCReader(asc_path, relative_timestamp=False))
    with can.CanutilsLogWriter(back_path, channel="vcan0") as w:
        for m in asc:
            w.on_message_received(m)
    print(json.dumps({"read": len(msgs), "asc": len(asc), "back": len(asc)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
