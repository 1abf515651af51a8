"""The live Foxglove view: fleet keys in, Foxglove messages out, on loopback only."""

from __future__ import annotations

import base64
import os
import socket

import numpy as np
import pytest
from testkit import free_port, wait_for

from fleetlib import keys, msgs
from fleetlib.bus import NetConfig, open_session

foxglove = pytest.importorskip("foxglove", reason="foxglove-sdk is not installed (pip install 'mrslam[viewer]')")

from fleet.viewer import LiveViewer  # noqa: E402


def test_viewer_forwards_the_fleet_and_speaks_websocket():
    ep = f"tcp/127.0.0.1:{free_port()}"
    a = open_session(NetConfig(listen=(ep,)))
    b = open_session(NetConfig(connect=(ep,)))
    v = LiveViewer(a, ["r1"], port=free_port(), start_poses={"r1": [1.0, 0.0, 0.0]})
    try:
        with pytest.raises(ValueError):
            LiveViewer(a, ["r1"], host="0.0.0.0")
        lm = [msgs.LandmarkEstimate(id=1, mean=[1.0, 0.0], cov=[[0.01, 0.0], [0.0, 0.01]])]
        cam = msgs.Camera(stamp=0.5, width=4, height=2, rgb=bytes(24), depth=bytes(32), fx=1, fy=1, cx=2, cy=1)
        out = [
            (keys.SIM_WORLD, msgs.World(landmarks=[msgs.WorldLandmark(id=1, color=[1, 0, 0], position=[2.0, 0.0])],
                                        robots=[], walls=[[[0, 0], [1, 0]]], obstacles=[{"center": [0, 1], "size": [1, 1]}])),
            (keys.truth("r1"), msgs.Truth(stamp=0.5, pose=[1.0, 0.0, 0.0])),
            (keys.map_("r1"), msgs.Map(stamp=0.5, frame="r1/start", pose=[0, 0, 0], pose_cov=np.eye(3).tolist(),
                                       landmarks=lm)),
            (keys.merged("r1"), msgs.Merged(stamp=0.5, frame="r1/start", pose=[0, 0, 0], pose_cov=np.eye(3).tolist(),
                                            landmarks=lm, merged_with=["r2"], T_self_peer={})),
            (keys.camera("r1"), cam),
        ]
        topics = {"/world", "/truth", "/robot/r1/map", "/robot/r1/merged", "/robot/r1/camera"}

        def send_until_seen():
            for k, m in out:
                b.put(k, msgs.encode(m))
            return topics <= set(v.counts)

        wait_for(send_until_seen, what=f"viewer counts {dict(v.counts)}")
        # a WebSocket handshake with the Foxglove subprotocol, on loopback
        with socket.create_connection(("127.0.0.1", v.port), timeout=10) as s:
            key = base64.b64encode(os.urandom(16)).decode()
            s.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{v.port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                       f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                       f"Sec-WebSocket-Protocol: foxglove.sdk.v1, foxglove.websocket.v1\r\n\r\n").encode())
            head = s.recv(4096).decode(errors="replace")
        assert head.startswith("HTTP/1.1 101"), head
        assert "foxglove" in head.lower()
    finally:
        v.stop()
        b.close()
        a.close()
