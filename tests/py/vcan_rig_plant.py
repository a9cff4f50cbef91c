#!/usr/bin/env python3
"""A python-can peer in place of the plant emulator on a rig's own bus: a single tank (the lab
rig of rigs/lab-rig) simulated in Python, its frames encoded with cantools from the rig's DBC.

    vcan_rig_plant.py IFACE SPEED DBC READY_FILE LOG_JSON

Every 50 ms of bench time (wall = bench / SPEED) it sends TankLevels (Level1_mm, LevelCounter)
and PumpFlow (Flow_lpm, FlowCounter) with 29-bit IDs, and applies the last PumpDrive.Speed_pct it
received (pump: 1.5 cm^3/s per %, first-order lag of 0.5 s; tank 1: 154 cm^2, no outflow). H1
starts at 20 cm; after 150 bench seconds it checks that the diag node's P loop brought H1 to
35 cm (within 1.5 cm over the last 20 s) and drove the pump by PumpDrive frames that carry the
P mode. (The single tank has no outlet: a pure integrator, which P holds without offset; a
PI's overshoot could never drain.) Prints a JSON summary; exits 1 with the reason on stderr when a check fails.
"""
import json
import sys
import time

import can
import cantools

A1_CM2 = 154.0
GAIN = 1.5
TAU_S = 0.5
PERIOD_S = 0.05
RUN_S = 150.0
SETPOINT_CM = 35.0


def main(iface, speed, dbc_path, ready_file, log_path):
    speed = float(speed)
    db = cantools.database.load_file(dbc_path, strict=True)
    levels = db.get_message_by_name("TankLevels")
    flow = db.get_message_by_name("PumpFlow")
    drive = db.get_message_by_name("PumpDrive")
    h1, q, u = 20.0, 0.0, 0.0
    counter = 0
    drives = []          # (bench s, Speed_pct, DriveMode)
    track = []           # (bench s, H1)
    with can.Bus(interface="socketcan", channel=iface) as bus:
        open(ready_file, "w").write("ready\n")
        t0 = time.monotonic()
        next_sample = 0.0
        last_t = 0.0
        while True:
            t = (time.monotonic() - t0) * speed
            if t > RUN_S:
                break
            # Integrate the tank and the pump lag up to t (explicit Euler on 1 ms steps).
            while last_t < t:
                dt = min(0.001, t - last_t)
                q += (GAIN * u - q) * dt / TAU_S
                h1 = max(0.0, h1 + q / A1_CM2 * dt)
                last_t += dt
            if t >= next_sample:
                next_sample += PERIOD_S
                lv = levels.encode({"Level1_mm": h1 * 10.0, "LevelState": 0,
                                    "LevelCounter": counter % 16, "Temperature_C": 21.5})
                fl = flow.encode({"Flow_lpm": q * 60.0 / 1000.0, "FlowCounter": counter % 16})
                counter += 1
                bus.send(can.Message(arbitration_id=levels.frame_id, data=lv, is_extended_id=True))
                bus.send(can.Message(arbitration_id=flow.frame_id, data=fl, is_extended_id=True))
                track.append((t, h1))
            m = bus.recv(timeout=0.001)
            if m is None or not m.is_extended_id or m.arbitration_id != drive.frame_id:
                continue
            v = drive.decode(bytes(m.data), decode_choices=False)
            u = float(v["Speed_pct"])
            drives.append((t, u, int(v["DriveMode"])))
    json.dump({"drives": drives[:2000], "track": track[::20]}, open(log_path, "w"))
    errors = []
    end = [h for t, h in track if t > RUN_S - 20.0]
    if not end or max(abs(h - SETPOINT_CM) for h in end) > 1.5:
        errors.append(f"H1 over the last 20 s: {end[:3]}..{end[-3:]} (want {SETPOINT_CM} +- 1.5 cm)")
    if len(drives) < 100:
        errors.append(f"only {len(drives)} PumpDrive frames received")
    modes = {mode for _, _, mode in drives}
    if modes != {2}:
        errors.append(f"PumpDrive.DriveMode values {sorted(modes)} (want 2 = p)")
    print(json.dumps({"samples_sent": counter, "drives": len(drives),
                      "h1_end_cm": end[-1] if end else None}))
    if errors:
        sys.exit("vcan_rig_plant.py: " + "; ".join(errors))


if __name__ == "__main__":
    if len(sys.argv) != 6:
        sys.exit(__doc__)
    main(*sys.argv[1:])
