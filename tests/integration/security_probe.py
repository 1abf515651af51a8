"""A victim process for the access-control tests: one Zenoh session of the secure fleet as
``--identity`` (default observer) that records every sample and liveliness token it receives.

It waits for two end markers from the attacker (``END_KEY`` with payloads ``end:N``, the
attacker sends its whole round of forged and genuine messages before each marker), so a
whole round was sent on an established route after the first marker arrived. It then queries
``robot/robot2/posterior`` and ``robot/robot1/posterior``, lists the liveliness tokens, prints
one JSON object and exits 0 (1 after ``--timeout`` s without the markers).

    python security_probe.py FLEET --mode peer --listen tls/127.0.0.1:P
    python security_probe.py FLEET --mode client --connect tls/127.0.0.1:R
"""

from __future__ import annotations

import argparse
import json
import sys
import threading

from fleetlib import bus, config, security

END_KEY = "robot/robot1/landmarks"
QUERIES = ("robot/robot2/posterior", "robot/robot1/posterior")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("fleet")
    ap.add_argument("--identity", default="observer")
    ap.add_argument("--mode", default="peer")
    ap.add_argument("--listen", action="append", default=[])
    ap.add_argument("--connect", action="append", default=[])
    ap.add_argument("--timeout", type=float, default=30.0)
    args = ap.parse_args()
    cfg = config.load(args.fleet)
    net = security.secure_net(cfg, args.fleet, args.identity, bus.NetConfig(
        mode=args.mode, listen=tuple(args.listen) or bus.DEFAULT_LISTEN, connect=tuple(args.connect)))
    s = bus.open_session(net)
    lock = threading.Lock()
    samples: list[list[str]] = []     # [key, payload, kind]
    tokens: list[str] = []
    ends: list[int] = []
    done = threading.Event()

    def on_sample(smp) -> None:
        key, data = str(smp.key_expr), smp.payload.to_bytes().decode(errors="replace")
        with lock:
            samples.append([key, data, str(smp.kind)])
            if key == END_KEY and data.startswith("end:"):
                ends.append(int(data[4:]))
                if max(ends) >= min(ends) + 1:
                    done.set()

    def on_token(smp) -> None:
        with lock:
            tokens.append(f"{smp.kind}:{smp.key_expr}")

    s.declare_subscriber("**", on_sample)
    s.liveliness().declare_subscriber("**", on_token, history=True)
    print("READY", flush=True)
    ok = done.wait(args.timeout)
    replies: dict[str, list[list[str]]] = {}
    for q in QUERIES:
        replies[q] = [[str(r.ok.key_expr), r.ok.payload.to_bytes().decode(errors="replace")]
                      for r in s.get(q, timeout=2.0) if r.ok is not None]
    live = sorted(str(r.ok.key_expr) for r in s.liveliness().get("**", timeout=2.0) if r.ok is not None)
    with lock:
        out = {"ok": ok, "samples": samples, "tokens_seen": tokens, "tokens_now": live, "replies": replies}
    print(json.dumps(out), flush=True)
    s.close()
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
