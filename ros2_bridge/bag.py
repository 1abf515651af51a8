"""A rosbag2 directory from fleet samples: the core of `fleet export ros2bag`.

``write_bag`` translates (key, log time, msgpack payload) records sample by sample with the
bridge's own conversions (``convert.Translator``) into the topics the live bridge publishes
(plus ``/<name>/cmd_vel`` when the translator includes it) and writes them with rosbags'
rosbag2 writer: MCAP storage, ``ros2msg`` schemas, ``cdr`` messages, ``metadata.yaml``
(rosbag2 version 9, Jazzy's). A separate bag from the project's msgpack MCAP, because
``ros2 bag play`` wants one serialisation format per bag. A record that does not decode is
counted per key, reported, and left out. Reading run directories is the command's
(``fleet/export.py``).
"""

from __future__ import annotations

import logging
from collections import Counter, defaultdict
from pathlib import Path
from typing import Iterable

from fleetlib.errors import BridgeError, MessageError

log = logging.getLogger("ros2_bridge.bag")

BAG_VERSION = 9


def write_bag(records: Iterable[tuple[str, int, bytes]], out: str | Path, tr) -> dict:
    """Write the rosbag2 directory ``out`` from ``records`` ((key, log time ns, msgpack
    payload), in log-time order) translated by ``tr`` (a ``convert.Translator``); return
    the summary (``topics`` {name: {type, count}}, ``skipped`` {key: count}, ``messages``)."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from . import wire

    ts = wire.typestore()
    counts: Counter = Counter()
    types: dict[str, str] = {}
    skipped: dict[str, int] = defaultdict(int)
    reasons: dict[str, str] = {}
    n_in = 0
    with Writer(Path(out), version=BAG_VERSION, storage_plugin=StoragePlugin.MCAP) as writer:
        conns: dict[str, object] = {}
        for key, log_time, data in records:
            n_in += 1
            try:
                outs = tr.translate(key, data)
            except (MessageError, BridgeError) as e:
                skipped[key] += 1
                reasons.setdefault(key, str(e))
                continue
            for o in outs:
                c = conns.get(o.topic.name)
                if c is None:
                    c = conns[o.topic.name] = writer.add_connection(o.topic.name, o.topic.msgtype, typestore=ts,
                                                                    serialization_format="cdr")
                    types[o.topic.name] = o.topic.msgtype
                writer.write(c, int(log_time), wire.cdr_encode(o.msg, o.topic.msgtype))
                counts[o.topic.name] += 1
    for key, why in reasons.items():
        log.warning("%s: %d recorded message(s) left out (first: %s)", key, skipped[key], why)
    return {"bag": str(out), "storage": "mcap", "serialization": "cdr", "version": BAG_VERSION,
            "recorded_messages": n_in, "messages": sum(counts.values()),
            "topics": {t: {"type": types[t], "count": counts[t]} for t in sorted(counts)},
            "skipped": dict(skipped)}
