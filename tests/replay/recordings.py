"""Reading brace's MCAP recordings as any MCAP user would (the `mcap` reader and the schemas each
file embeds), for the replay tests and scripts/record-fixtures.sh.

`python -m tests.replay.recordings same A.mcap B.mcap` exits 0 when the two files carry the same
messages (decoded, per key, in order, with their simulated times), 1 naming the first difference."""

import sys
from collections import defaultdict
from pathlib import Path

from google.protobuf.json_format import MessageToDict
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

# Fields that measure wall time on the machine that ran them (brace replay ignores them too).
WALL_CLOCK = {"MpcSolution": {"solveUs"}, "WallList": {"computeUs"}, "GroundTruth": {"publishUnixTimeS"}}


def decoded(path: Path) -> dict[str, list]:
    """Every message of a finished recording, decoded with the schemas it embeds, per key (the topic
    under brace/<robot_id>/): (schema, channel, message, decoded proto) in file order."""
    per_key = defaultdict(list)
    with Path(path).open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, proto in reader.iter_decoded_messages():
            per_key[channel.topic.split("/", 2)[2]].append((schema, channel, message, proto))
    return per_key


def messages_by_key(path: Path) -> dict[str, list[tuple[int, dict]]]:
    """Decoded messages per key in order as (publish time ns, fields), without the fields that
    measure wall time and without sim/status (the simulator's latency figures)."""
    out = {}
    for key, messages in decoded(path).items():
        if key == "sim/status":
            continue
        rows = []
        for _, _, message, proto in messages:
            d = MessageToDict(proto)
            for field in WALL_CLOCK.get(type(proto).__name__, ()):
                d.pop(field, None)
            rows.append((message.publish_time, d))
        out[key] = rows
    return out


def first_difference(a: Path, b: Path) -> str | None:
    """Where two recordings' messages first differ (None: they carry the same messages)."""
    x, y = messages_by_key(a), messages_by_key(b)
    if x.keys() != y.keys():
        return f"keys differ: {sorted(x.keys() ^ y.keys())}"
    for key in sorted(x):
        if len(x[key]) != len(y[key]):
            return f"{key}: {len(x[key])} against {len(y[key])} messages"
        for i, (m, n) in enumerate(zip(x[key], y[key], strict=True)):
            if m != n:
                return f"{key} message {i} (t = {m[0] * 1e-9:.3f} s) differs"
    return None


if __name__ == "__main__":
    if len(sys.argv) != 4 or sys.argv[1] != "same":
        sys.exit("usage: python -m tests.replay.recordings same A.mcap B.mcap")
    difference = first_difference(Path(sys.argv[2]), Path(sys.argv[3]))
    if difference:
        print(difference)
    sys.exit(1 if difference else 0)
