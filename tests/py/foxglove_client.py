"""A Foxglove WebSocket client, as the Foxglove app is one: connects with the SDK's
subprotocol, subscribes to every channel as it is advertised, and counts the messages each
channel delivers, checking each against its advertised JSON Schema (the keys of a message are
the schema's properties, numbers where the schema says number).

Stops when every advertised channel has delivered --min messages, every --expect-topic is
advertised, and no channel was advertised for --settle s; or at --timeout. Prints one JSON
report on stdout: {"server": ..., "channels": {topic: {...}}, "errors": [...]}; exit code 0
when complete without errors, 1 otherwise.

Protocol: https://github.com/foxglove/ws-protocol/blob/main/docs/spec.md (text frames are JSON
ops; binary frame 0x01 is message data: u32 subscription id, u64 log time, payload).
"""

import argparse
import json
import struct
import sys
import time

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


def check_message(topic, schema, payload, errors):
    try:
        msg = json.loads(payload)
    except ValueError as e:
        errors.append(f"{topic}: message is not JSON: {e}")
        return None
    if not isinstance(msg, dict):
        errors.append(f"{topic}: message is not a JSON object")
        return None
    props = schema.get("properties", {})
    required = set(schema.get("required", props))
    keys = set(msg)
    if not required <= keys or not keys <= set(props):
        errors.append(
            f"{topic}: keys {sorted(keys)} do not fit the schema (required {sorted(required)}, allowed {sorted(props)})"
        )
    for k, v in msg.items():
        ty = props.get(k, {}).get("type")
        if ty in ("number", "integer") and not (
            isinstance(v, (int, float)) and not isinstance(v, bool) or v is None
        ):
            errors.append(f"{topic}.{k}: {v!r} is not a number")
        if ty == "boolean" and not isinstance(v, bool):
            errors.append(f"{topic}.{k}: {v!r} is not a boolean")
        if ty == "string" and not isinstance(v, str):
            errors.append(f"{topic}.{k}: {v!r} is not a string")
    return msg


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("url")
    ap.add_argument("--timeout", type=float, default=60.0)
    ap.add_argument("--min", type=int, default=3)
    ap.add_argument("--settle", type=float, default=2.0)
    ap.add_argument("--expect-topic", action="append", default=[])
    a = ap.parse_args()

    deadline = time.monotonic() + a.timeout
    errors = []
    channels = {}  # channel id -> info
    by_sub = {}  # subscription id -> channel id
    server = None
    last_advert = time.monotonic()
    next_sub = 1
    while True:
        try:
            ws = connect(a.url, subprotocols=SUBPROTOCOLS, open_timeout=5)
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)
    with ws:
        subprotocol = ws.subprotocol
        while time.monotonic() < deadline:
            advertised = {c["topic"] for c in channels.values()}
            complete = (
                channels
                and all(c["count"] >= a.min for c in channels.values())
                and all(t in advertised for t in a.expect_topic)
                and time.monotonic() - last_advert >= a.settle
            )
            if complete:
                break
            try:
                frame = ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            except ConnectionClosed as e:
                errors.append(f"the server closed the connection: {e}")
                break
            if isinstance(frame, str):
                op = json.loads(frame)
                kind = op.get("op")
                if kind == "serverInfo":
                    server = op.get("name")
                elif kind == "advertise":
                    subs = []
                    for c in op["channels"]:
                        try:
                            schema = json.loads(c.get("schema") or "{}")
                        except ValueError as e:
                            errors.append(f"{c['topic']}: schema is not JSON: {e}")
                            schema = {}
                        channels[c["id"]] = {
                            "topic": c["topic"],
                            "encoding": c.get("encoding"),
                            "schemaName": c.get("schemaName"),
                            "schemaEncoding": c.get("schemaEncoding"),
                            "schema": c.get("schema"),
                            "parsed": schema,
                            "count": 0,
                            "first_log_time": None,
                            "last_log_time": None,
                            "sample": None,
                        }
                        by_sub[next_sub] = c["id"]
                        subs.append({"id": next_sub, "channelId": c["id"]})
                        next_sub += 1
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                    last_advert = time.monotonic()
                elif kind == "unadvertise":
                    for cid in op.get("channelIds", []):
                        channels.pop(cid, None)
            elif frame and frame[0] == 0x01:
                sub, log_time = struct.unpack_from("<IQ", frame, 1)
                ch = channels.get(by_sub.get(sub))
                if ch is None:
                    continue
                msg = check_message(ch["topic"], ch["parsed"], frame[13:], errors)
                if ch["last_log_time"] is not None and log_time < ch["last_log_time"]:
                    errors.append(f"{ch['topic']}: log time went back")
                if ch["first_log_time"] is None:
                    ch["first_log_time"] = log_time
                ch["last_log_time"] = log_time
                ch["count"] += 1
                if ch["sample"] is None:
                    ch["sample"] = msg
    advertised = {c["topic"] for c in channels.values()}
    for t in a.expect_topic:
        if t not in advertised:
            errors.append(f"{t}: never advertised")
    for c in channels.values():
        if c["count"] < a.min:
            errors.append(f"{c['topic']}: {c['count']} messages, want {a.min}")
        del c["parsed"]
    report = {
        "server": server,
        "subprotocol": subprotocol,
        "channels": {c["topic"]: c for c in channels.values()},
        "errors": errors,
    }
    json.dump(report, sys.stdout)
    return 0 if not errors else 1


if __name__ == "__main__":
    sys.exit(main())
