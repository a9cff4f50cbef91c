#!/usr/bin/env python3
"""Drives a plant-emulator running alone on a SocketCAN bus with python-can, decoding with
cantools (dbc/tank.dbc):

    vcan_plant.py IFACE SPEED DBC READY_FILE LOG_JSON

Timeline in bench seconds (wall = bench / SPEED), from the first PlantLevels frame seen:
  0-10 s   PumpCmd 0 %  every 100 ms;
  10-30 s  PumpCmd 80 % every 100 ms; at 15 s a BenchFaultCmd injects a 0.02 cm2 leak.
Checks: TruthState.TruePumpCmd_pct is 0 before 10 s and 80 after 12 s; PlantInflow.Qi_cm3s at
the end is well above its value at 10 s; TruthLeak shows 0 before 15 s and 0.02 cm2 after 17 s.
Writes every received frame (id, data hex, cantools values) to LOG_JSON; exits 1 with the
reason on stderr when a check fails.
"""
import json
import sys
import time

import can
import cantools


def crc8_autosar(data):
    """CRC-8/AUTOSAR (poly 0x2F, init 0xFF, xorout 0xFF, not reflected; check 0xDF)."""
    crc = 0xFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = ((crc << 1) ^ 0x2F) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


assert crc8_autosar(b"123456789") == 0xDF


def protect_pump_cmd(pump, data):
    """The E2E CRC of PumpCmd (dbc/tank.dbc, CmdCrc): CRC-8/AUTOSAR over the data ID (the
    frame ID, low byte then high byte) and every payload byte but the CRC's."""
    crc_byte = pump.get_signal_by_name("CmdCrc").start // 8
    data = bytearray(data)
    body = data[:crc_byte] + data[crc_byte + 1:]
    data[crc_byte] = crc8_autosar(pump.frame_id.to_bytes(2, "little") + body)
    return bytes(data)


def main(iface, speed, dbc_path, ready_file, log_path):
    speed = float(speed)
    db = cantools.database.load_file(dbc_path, strict=True)
    pump = db.get_message_by_name("PumpCmd")
    fault = db.get_message_by_name("BenchFaultCmd")
    log = []
    with can.Bus(interface="socketcan", channel=iface) as bus:
        open(ready_file, "w").write("ready\n")
        t_start = None
        deadline = time.monotonic() + 120
        next_cmd = 0.0
        seq = 0
        injected = False
        truth_pump = []   # (bench s, TruePumpCmd_pct)
        inflow = []       # (bench s, Qi)
        truth_leak = []   # (bench s, area)
        while True:
            now = time.monotonic()
            if now > deadline:
                sys.exit("vcan_plant.py: no PlantLevels within 120 s or timeline overran")
            t = None if t_start is None else (now - t_start) * speed
            if t is not None:
                if t >= 30.0:
                    break
                if t >= next_cmd:
                    pct = 0.0 if t < 10.0 else 80.0
                    data = protect_pump_cmd(pump, pump.encode(
                        {"PumpCmd_pct": pct, "CtrlMode": 0, "Interlock": 0,
                         "SensorTimeout": 0, "CmdSeq": seq % 256, "CmdCrc": 0}))
                    bus.send(can.Message(arbitration_id=pump.frame_id, data=data, is_extended_id=False))
                    seq += 1
                    next_cmd += 0.1
                if t >= 15.0 and not injected:
                    data = fault.encode({"FaultKind": 1, "FaultAction": 1, "FaultMagnitude": 0.02,
                                         "FaultRamp_s": 0})
                    bus.send(can.Message(arbitration_id=fault.frame_id, data=data, is_extended_id=False))
                    injected = True
            m = bus.recv(timeout=0.002)
            if m is None or m.is_error_frame or m.is_remote_frame or m.is_extended_id:
                continue
            data = bytes(m.data)
            values = None
            try:
                msg = db.get_message_by_frame_id(m.arbitration_id)
                if msg.length == len(data):
                    values = {k: float(v) for k, v in db.decode_message(m.arbitration_id, data, decode_choices=False).items()}
            except KeyError:
                msg = None
            if msg is not None and msg.name == "PlantLevels" and t_start is None:
                t_start = time.monotonic()
                t = 0.0
            log.append({"id": m.arbitration_id, "data": data.hex(), "values": values,
                        "t_s": t, "name": msg.name if msg else None})
            if t is None or values is None:
                continue
            if msg.name == "TruthState":
                truth_pump.append((t, values["TruePumpCmd_pct"]))
            elif msg.name == "PlantInflow":
                inflow.append((t, values["Qi_cm3s"]))
            elif msg.name == "TruthLeak":
                truth_leak.append((t, values["TrueLeakArea_cm2"]))
    json.dump(log, open(log_path, "w"))
    errors = []
    early = [p for t, p in truth_pump if 1.5 < t < 9.5]
    late = [p for t, p in truth_pump if t > 12.0]
    if not early or any(abs(p) > 0.01 for p in early):
        errors.append(f"TruePumpCmd_pct before 10 s: {early} (want 0)")
    if not late or any(abs(p - 80.0) > 0.01 for p in late):
        errors.append(f"TruePumpCmd_pct after 12 s: {late} (want 80)")
    q10 = [q for t, q in inflow if 8.0 < t < 10.0]
    qend = [q for t, q in inflow if t > 27.0]
    if not q10 or not qend or min(qend) < max(q10) + 20.0:
        errors.append(f"PlantInflow did not rise: Qi near 10 s {q10[-5:]}, at the end {qend[-5:]}")
    before = [a for t, a in truth_leak if t < 14.5]
    after = [a for t, a in truth_leak if t > 17.0]
    if not before or any(a != 0.0 for a in before):
        errors.append(f"TruthLeak area before the injection: {before}")
    if not after or any(abs(a - 0.02) > 1e-5 for a in after):
        errors.append(f"TruthLeak area after the injection: {after} (want 0.02)")
    print(json.dumps({"frames": len(log), "truth_pump": len(truth_pump), "inflow": len(inflow),
                      "truth_leak": len(truth_leak), "pump_cmds_sent": seq}))
    if errors:
        sys.exit("vcan_plant.py: " + "; ".join(errors))


if __name__ == "__main__":
    if len(sys.argv) != 6:
        sys.exit(__doc__)
    main(*sys.argv[1:])
