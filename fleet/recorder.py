"""The run recorder: every key expression of a fleet into ``recording.mcap``, plus the
per-robot files of the run directory (docs/run_dir.md).

One Zenoh subscriber on ``**`` and one liveliness subscriber on ``**`` feed a queue; a
writer thread drains it, so Zenoh's callback threads never wait on the disk.

MCAP layout: one channel per key expression, message encoding ``"msgpack"`` (the bytes as
they travelled), schema name = the payload's ``schema`` field ("Odom/1"); for the
project's own schemas the schema record carries msgspec's JSON Schema of the struct
(encoding ``"jsonschema"``), for anything else it is empty. ``log_time`` is the wall
clock at reception, ``publish_time`` the payload's simulated ``stamp``. Liveliness
tokens (``robot/<name>/alive``, ``sim/ready``) are recorded on their key as msgpack
``{"schema": "Liveliness/1", "stamp": <last sim time>, "alive": bool}``.

Camera frames are large (160x120 RGB-D is 134 kB): by default they are recorded at a
reduced rate (``camera_hz``, 2 Hz per robot); ``camera_hz=None`` keeps every frame and
``camera_hz=0`` none.
"""

from __future__ import annotations

import logging
import math
import os
import queue
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Iterable

import msgspec

from fleetlib import keys, msgs
from fleetlib.errors import MessageError

from .rundir import robot_dir, tum_line, write_json_atomic

log = logging.getLogger("fleet.recorder")

DEFAULT_CAMERA_HZ = 2.0
LIVELINESS_SCHEMA = "Liveliness/1"


class _Head(msgspec.Struct):
    schema: str = ""
    stamp: float = 0.0


_HEAD = msgspec.msgpack.Decoder(_Head)


def _schema_classes() -> dict[str, type]:
    out = {}
    for obj in vars(msgs).values():
        if isinstance(obj, type) and issubclass(obj, msgs.Msg) and obj is not msgs.Msg and obj.SCHEMA:
            out[obj.SCHEMA] = obj
    return out


SCHEMAS = _schema_classes()


def _jsonschema(name: str) -> tuple[str, bytes]:
    cls = SCHEMAS.get(name)
    if cls is None:
        return "", b""
    try:
        return "jsonschema", msgspec.json.encode(msgspec.json.schema(cls))
    except (TypeError, ValueError):  # pragma: no cover - every struct of msgs has a schema
        return "", b""


class _Robot:
    def __init__(self) -> None:
        self.estimate: list[str] = []
        self.truth: list[str] = []
        self.frame = ""
        self.map: dict | None = None
        self.merged: dict | None = None
        self.map_before_merge: dict | None = None
        self.stats: dict | None = None
        self.first_truth: list[float] | None = None
        self.last_truth_stamp = -math.inf
        self.last_pose_stamp = -math.inf


class RunRecorder:
    """Records a fleet's traffic into ``run_dir`` (see the module docstring).

    ``start_poses`` (name -> [x, y, theta], world frame) are the robots' true start poses
    (the fleet file's); without them the first ``sim/truth/<name>`` sample is used.
    """

    def __init__(
        self,
        run_dir: str | os.PathLike,
        *,
        robots: Iterable[str] = (),
        start_poses: dict[str, list[float]] | None = None,
        camera_hz: float | None = DEFAULT_CAMERA_HZ,
        record_mcap: bool = True,
        mcap_name: str = "recording.mcap",
    ) -> None:
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.camera_hz = camera_hz
        self.start_poses = {k: [float(v) for v in p] for k, p in (start_poses or {}).items()}
        self.robots: dict[str, _Robot] = {n: _Robot() for n in robots}
        self.world: dict | None = None
        self.lock = threading.Lock()
        # live state for the progress view
        self.clock_stamp = 0.0
        self.clock_rtf = 0.0
        self.status: dict | None = None
        self.stats: dict[str, dict] = {}
        self.alive: set[str] = set()
        self.sim_ready = False
        self.messages = 0
        self.bytes = 0
        self.camera_skipped = 0
        self.decode_errors: dict[str, int] = defaultdict(int)
        self._cam_last: dict[str, float] = {}
        self._q: queue.Queue = queue.Queue()
        self._subs: list = []
        self._writer = None
        self._mcap_file = None
        self._channels: dict[tuple[str, str], int] = {}
        self._schema_ids: dict[str, int] = {}
        if record_mcap:
            from mcap.writer import Writer

            self._mcap_file = open(self.run_dir / mcap_name, "wb")
            self._writer = Writer(self._mcap_file)
            self._writer.start(profile="", library="mrslam fleet.recorder")
        self._thread = threading.Thread(target=self._drain, name="recorder", daemon=True)
        self._closed = False
        self._thread.start()

    # -- inputs ----------------------------------------------------------------------------
    def attach(self, session) -> None:
        """Subscribe to every key expression and every liveliness token of the session."""
        import zenoh

        def on_sample(sample) -> None:
            self.offer(str(sample.key_expr), sample.payload.to_bytes())

        def on_token(sample) -> None:
            self.offer_liveliness(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        self._subs.append(session.declare_subscriber(keys.EVERYTHING, on_sample))
        self._subs.append(session.liveliness().declare_subscriber(keys.EVERYTHING, on_token, history=True))

    def offer(self, key: str, data: bytes, log_time_ns: int | None = None) -> None:
        """Queue one sample (thread-safe). Camera frames are thinned to ``camera_hz`` here."""
        t = time.time_ns() if log_time_ns is None else log_time_ns
        if key.endswith("/camera") and self.camera_hz is not None:
            if self.camera_hz <= 0:
                self.camera_skipped += 1
                return
            try:
                stamp = _HEAD.decode(data).stamp
            except (msgspec.DecodeError, msgspec.ValidationError):
                stamp = None
            if stamp is not None:
                last = self._cam_last.get(key)
                if last is not None and stamp < last + 1.0 / self.camera_hz - 1e-6:
                    self.camera_skipped += 1
                    return
                self._cam_last[key] = stamp
        self._q.put((key, data, t))

    def offer_liveliness(self, key: str, alive: bool, log_time_ns: int | None = None) -> None:
        t = time.time_ns() if log_time_ns is None else log_time_ns
        payload = msgspec.msgpack.encode({"schema": LIVELINESS_SCHEMA, "stamp": self.clock_stamp, "alive": bool(alive)})
        self._q.put((key, payload, t))

    # -- the writer thread -----------------------------------------------------------------
    def _drain(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            try:
                self._handle(*item)
            except Exception as e:  # noqa: BLE001 - one bad sample never stops the recording
                log.warning("recorder: could not handle a sample on %s: %s", item[0], e)

    def _channel(self, key: str, schema: str) -> int:
        ch = self._channels.get((key, schema))
        if ch is None:
            sid = self._schema_ids.get(schema)
            if sid is None:
                enc, data = _jsonschema(schema)
                sid = self._schema_ids[schema] = self._writer.register_schema(name=schema or "unknown", encoding=enc, data=data)
            ch = self._channels[(key, schema)] = self._writer.register_channel(
                topic=key, message_encoding="msgpack", schema_id=sid
            )
        return ch

    def _handle(self, key: str, data: bytes, log_time_ns: int) -> None:
        try:
            head = _HEAD.decode(data)
        except (msgspec.DecodeError, msgspec.ValidationError):
            head = _Head()
        stamp = head.stamp if isinstance(head.stamp, float) and math.isfinite(head.stamp) else 0.0
        self.messages += 1
        self.bytes += len(data)
        if self._writer is not None:
            ch = self._channel(key, head.schema)
            self._writer.add_message(ch, log_time=log_time_ns, data=data, publish_time=max(int(stamp * 1e9), 0),
                                     sequence=self.messages)
        self._ingest(key, head.schema, data)

    def _decode(self, key: str, data: bytes, cls):
        try:
            return msgs.decode(data, cls)
        except MessageError:
            self.decode_errors[key] += 1
            return None

    def _robot(self, name: str) -> _Robot:
        r = self.robots.get(name)
        if r is None:
            r = self.robots[name] = _Robot()
        return r

    def _ingest(self, key: str, schema: str, data: bytes) -> None:
        """Update the run-directory state from one sample."""
        if key == keys.SIM_CLOCK:
            m = self._decode(key, data, msgs.Clock)
            if m is not None:
                self.clock_stamp, self.clock_rtf = m.stamp, m.real_time_factor
            return
        if key == keys.SIM_STATUS:
            m = self._decode(key, data, msgs.SimStatus)
            if m is not None:
                self.status = msgspec.to_builtins(m)
            return
        if key == keys.SIM_WORLD:
            m = self._decode(key, data, msgs.World)
            if m is not None and self.world is None:
                self.world = msgspec.to_builtins(m)
            return
        if key == keys.SIM_READY and schema == LIVELINESS_SCHEMA:
            self.sim_ready = bool(msgspec.msgpack.decode(data).get("alive"))
            return
        name = keys.robot_of(key)
        if name is None:
            return
        topic = key.rsplit("/", 1)[1]
        if keys.is_truth(key):
            m = self._decode(key, data, msgs.Truth)
            if m is None:
                return
            r = self._robot(name)
            if m.stamp > r.last_truth_stamp:
                r.last_truth_stamp = m.stamp
                r.truth.append(tum_line(m.stamp, m.pose))
                if r.first_truth is None:
                    r.first_truth = list(m.pose)
            return
        if topic == "alive" and schema == LIVELINESS_SCHEMA:
            with self.lock:
                if msgspec.msgpack.decode(data).get("alive"):
                    self.alive.add(name)
                else:
                    self.alive.discard(name)
            return
        if topic == "pose":
            m = self._decode(key, data, msgs.PoseEstimate)
            if m is not None:
                r = self._robot(name)
                r.estimate.append(tum_line(m.stamp, m.pose))
                r.last_pose_stamp = max(r.last_pose_stamp, m.stamp)
                r.frame = m.frame
        elif topic == "map":
            m = self._decode(key, data, msgs.Map)
            if m is not None:
                r = self._robot(name)
                r.map = msgspec.to_builtins(m)
                if not r.frame:
                    r.frame = m.frame
        elif topic == "merged":
            m = self._decode(key, data, msgs.Merged)
            if m is not None:
                r = self._robot(name)
                if r.merged is None and r.map is not None:
                    r.map_before_merge = r.map
                r.merged = msgspec.to_builtins(m)
        elif topic == "stats":
            m = self._decode(key, data, msgs.AgentStats)
            if m is not None:
                d = msgspec.to_builtins(m)
                self._robot(name).stats = d
                with self.lock:
                    self.stats[name] = d

    # -- output ----------------------------------------------------------------------------
    def flush_queue(self, timeout_s: float = 10.0) -> None:
        """Wait until every queued sample has been handled (or the timeout passes)."""
        end = time.monotonic() + timeout_s
        while not self._q.empty() and time.monotonic() < end:
            time.sleep(0.02)

    def close(self) -> None:
        """Stop recording, finish the MCAP file and write the per-robot files."""
        if self._closed:
            return
        self._closed = True
        for s in self._subs:
            try:
                s.undeclare()
            except Exception as e:  # noqa: BLE001 - the session may be gone already
                log.debug("undeclare: %s", e)
        self._subs.clear()
        self._q.put(None)
        self._thread.join(timeout=60)
        if self._writer is not None:
            self._writer.finish()
            self._mcap_file.close()
        self.write_files()

    def write_files(self) -> None:
        rd = self.run_dir
        if self.world is not None:
            write_json_atomic(rd / "truth" / "landmarks.json",
                              [{"id": lm["id"], "position": lm["position"][:2]} for lm in self.world["landmarks"]])
        for name, r in sorted(self.robots.items()):
            d = robot_dir(rd, name)
            d.mkdir(parents=True, exist_ok=True)
            (d / "estimate.tum").write_text("".join(line + "\n" for line in r.estimate))
            (d / "truth.tum").write_text("".join(line + "\n" for line in r.truth))
            (d / "frame.txt").write_text((r.frame or f"{name}/start") + "\n")
            start = self.start_poses.get(name) or r.first_truth
            if start is None and self.world is not None:
                start = next((w["pose"] for w in self.world["robots"] if w["name"] == name), None)
            if start is not None:
                write_json_atomic(d / "start_pose.json", {"pose": [float(v) for v in start]})
            for fname, obj in (("map.json", r.map), ("merged.json", r.merged),
                               ("map_before_merge.json", r.map_before_merge), ("stats.json", r.stats)):
                if obj is not None:
                    write_json_atomic(d / fname, obj)

    def snapshot(self) -> dict:
        """The live state for the progress view."""
        with self.lock:
            return {
                "stamp": self.clock_stamp, "rtf": self.clock_rtf, "status": self.status,
                "stats": {k: dict(v) for k, v in self.stats.items()}, "alive": set(self.alive),
                "messages": self.messages, "bytes": self.bytes,
            }


def read_mcap(path: str | os.PathLike, topics: Iterable[str] | None = None):
    """Yield ``(topic, schema_name, log_time_ns, data)`` of an MCAP file in log-time order."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(topics=list(topics) if topics else None, log_time_order=True):
            yield channel.topic, (schema.name if schema else ""), message.log_time, message.data


def fetch_posteriors(session, names: list[str], rd: Path, timeout_s: float = 3.0) -> None:
    """Ask each agent's queryable ``robot/<name>/posterior`` and keep it in the run directory
    (``robots/<name>/posterior.json``), for the report's sparsity figures."""
    for n in names:
        try:
            replies = session.get(keys.posterior(n), timeout=timeout_s)
            for reply in replies:
                ok = getattr(reply, "ok", None)
                if ok is None:
                    continue
                m = msgs.decode(ok.payload.to_bytes(), msgs.Posterior)
                write_json_atomic(robot_dir(rd, n) / "posterior.json", msgspec.to_builtins(m))
                break
        except Exception as e:  # noqa: BLE001 - optional: the report falls back to the checkpoint
            log.info("no posterior from %s: %s", n, e)
