#!/usr/bin/env python3
"""Opens a tankbench recording with the Python tools a user would reach for.

    check_recording.py full FILE.mcap DBC...   seeking reader (make_reader) + cantools: every
                                               /can/raw frame that the DBCs decode (standard or
                                               extended IDs) must equal the decoded
                                               /can/<Message> message after it, value-table
                                               labels (<Signal>_label) included.
    check_recording.py stream FILE.mcap        non-seeking StreamReader (works on a crashed,
                                               truncated file): counts /can/raw messages up to
                                               the end or the first incomplete record.

Prints one JSON object on stdout; exits 1 (with the reason on stderr) on any disagreement,
2 when a package is missing.
"""
import base64
import json
import sys

try:
    import cantools
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader
except ImportError as e:  # pragma: no cover - depends on the machine
    print(f"check_recording.py: missing Python package: {e} (pip install mcap cantools)", file=sys.stderr)
    sys.exit(2)


def fail(msg):
    print(f"check_recording.py: {msg}", file=sys.stderr)
    sys.exit(1)


def full(path, dbc_paths):
    db = cantools.database.Database(strict=True)
    for p in dbc_paths:
        db.add_dbc_file(p)
    by_id = {(m.frame_id, m.is_extended_frame): m for m in db.messages}
    counts = {}
    raw = 0
    decoded_checked = 0
    pending = None  # (log_time, message name, cantools values) of the last decodable raw frame
    last_t = -1
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        if summary is None or summary.statistics is None:
            fail(f"{path}: no summary/statistics")
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            if message.log_time < last_t:
                fail(f"{path}: log time goes back at {message.log_time}")
            last_t = message.log_time
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == "/can/raw":
                raw += 1
                if pending is not None:
                    fail(f"{path}: decodable frame {pending[1]} at {pending[0]} ns has no decoded message")
                r = json.loads(message.data)
                data = base64.b64decode(r["data"])
                if len(data) != r["dlc"]:
                    fail(f"{path}: /can/raw at {message.log_time}: dlc {r['dlc']} but {len(data)} bytes")
                if r.get("rtr", False) or r.get("error", False):
                    continue
                m = by_id.get((r["id"], r.get("extended", False)))
                if m is None or m.length != len(data):
                    continue
                values = m.decode(data, decode_choices=False, scaling=True)
                labels = m.decode(data, decode_choices=True, scaling=True)
                pending = (message.log_time, m.name, values, labels)
            else:
                name = channel.topic[len("/can/"):]
                if pending is None or pending[1] != name or pending[0] != message.log_time:
                    fail(f"{path}: decoded {channel.topic} at {message.log_time} does not follow its raw frame (last: {pending and pending[:2]})")
                ours = json.loads(message.data)
                theirs = pending[2]
                for k in [k for k in ours if k.endswith("_label") and k[:-6] in theirs]:
                    label = ours.pop(k)
                    want = pending[3][k[:-6]]
                    if str(want) != label:
                        fail(f"{path}: {name}.{k} at {message.log_time}: recorded {label!r}, cantools {str(want)!r}")
                if set(ours) != set(theirs):
                    fail(f"{path}: {name} at {message.log_time}: signals {sorted(ours)} vs cantools {sorted(theirs)}")
                for k, v in theirs.items():
                    if abs(float(v) - float(ours[k])) > 1e-9 * (1 + abs(float(v))):
                        fail(f"{path}: {name}.{k} at {message.log_time}: recorded {ours[k]}, cantools {v}")
                decoded_checked += 1
                pending = None
    if pending is not None:
        fail(f"{path}: last decodable frame {pending[1]} has no decoded message")
    stats = summary.statistics
    per_channel = {summary.channels[c].topic: n for c, n in stats.channel_message_counts.items()}
    if per_channel != counts:
        fail(f"{path}: statistics {per_channel} vs messages read {counts}")
    print(json.dumps({"raw": raw, "decoded_checked": decoded_checked, "topics": counts,
                      "attachments": [a.name for a in summary.attachment_indexes],
                      "metadata": [m.name for m in summary.metadata_indexes]}))


def stream(path):
    raw_channels = set()
    raw = 0
    last_t = -1
    end = "complete"
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, validate_crcs=True).records:
                if isinstance(record, Channel) and record.topic == "/can/raw":
                    raw_channels.add(record.id)
                elif isinstance(record, Message) and record.channel_id in raw_channels:
                    if record.log_time < last_t:
                        fail(f"{path}: log time goes back at {record.log_time}")
                    last_t = record.log_time
                    raw += 1
        except (McapError, EOFError, ValueError) as e:
            end = f"{type(e).__name__}: {e}"
    print(json.dumps({"raw": raw, "end": end, "last_log_time": last_t}))


def main(argv):
    if len(argv) >= 4 and argv[1] == "full":
        full(argv[2], argv[3:])
    elif len(argv) == 3 and argv[1] == "stream":
        stream(argv[2])
    else:
        print(__doc__, file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main(sys.argv)
