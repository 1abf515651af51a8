"""``fleet secure``: the fleet's identities on the command line (fleetlib.security).

``fleet secure init [FLEET] [--out DIR] [--force] [--host H]``
    a certificate authority and one private key + certificate per identity (every robot,
    ``sim``, ``operator``, ``observer``, ``router``) in the fleet's ``[security] dir`` (or
    DIR). Keys are written with mode 0600, the directory 0700. Existing keys are kept
    unless ``--force``: re-running after adding a robot creates only the new robot's files.
``fleet secure zenoh-config [FLEET] --identity NAME [--connect EP] [--listen EP] [--mode M]``
    a Zenoh JSON5 configuration (mode, endpoints, the identity's TLS files, the fleet's
    access control, multicast scouting off) with which any Zenoh program joins the secure
    fleet as NAME, e.g. ``zenoh.Config.from_json5(text)`` in Python.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from fleetlib import security
from fleetlib.bus import NetConfig, config_dict, tls_endpoint
from fleetlib.cliargs import parse_args
from fleetlib.config import load
from fleetlib.errors import ConfigError


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    subs = {"init": init_main, "zenoh-config": zenoh_config_main}
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: fleet secure {init,zenoh-config} ...\n\n"
              "  init          a CA and a key + certificate per identity of the fleet\n"
              "  zenoh-config  a Zenoh JSON5 config to join the secure fleet as one identity\n\n"
              "`fleet secure SUBCOMMAND --help` for its options.", file=sys.stdout if argv else sys.stderr)
        return 0 if argv else 2
    if argv[0] not in subs:
        print(f"fleet secure: unknown subcommand {argv[0]!r} (init, zenoh-config)", file=sys.stderr)
        return 2
    return subs[argv[0]](argv[1:])


def init_main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="fleet secure init", description="Create the fleet's certificate authority "
                                 "and one key + certificate per identity (robots, sim, operator, observer, router).")
    ap.add_argument("fleet", nargs="?", default="fleet.toml", help="fleet file (default ./fleet.toml)")
    ap.add_argument("--out", default=None, metavar="DIR",
                    help="where to write (default: the fleet file's [security] dir, relative to the fleet file)")
    ap.add_argument("--force", action="store_true", help="replace existing keys and certificates (a new CA)")
    ap.add_argument("--host", action="append", default=[], metavar="HOST",
                    help="an extra IP address or DNS name for the certificates' subject alternative names")
    args = parse_args(ap, argv)
    if isinstance(args, int):
        return args
    cfg = load(args.fleet)
    out = Path(args.out) if args.out else security.secrets_dir(cfg, args.fleet)
    try:
        res = security.init_secrets(cfg, out, fleet_name=Path(args.fleet).stem, force=args.force, hosts=args.host)
    except (FileExistsError, ValueError) as e:
        print(f"fleet secure init: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"fleet secure init: cannot write {out}: {e}", file=sys.stderr)
        return 1
    for name, action in res.actions.items():
        print(f"{action:>8}  {res.directory / name}")
    if args.out and Path(args.out).resolve() != security.secrets_dir(cfg, args.fleet).resolve():
        print(f"fleet secure init: note: {args.fleet}'s [security] dir is {cfg.security.dir!r}; point it at "
              f"{args.out} (or copy the files there)", file=sys.stderr)
    if cfg.security.mode != "mtls":
        print(f"fleet secure init: note: set [security] mode = \"mtls\" in {args.fleet} to use them", file=sys.stderr)
    print(f"fleet secure init: keep {res.directory / security.CA_KEY} off every fleet host; give each host only "
          f"{security.CA_CERT} and its own identity's .pem and .key", file=sys.stderr)
    return 0


def zenoh_config_main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="fleet secure zenoh-config",
                                 description="Print a Zenoh JSON5 config that joins the secure fleet as one identity.")
    ap.add_argument("fleet", nargs="?", default="fleet.toml", help="fleet file (default ./fleet.toml)")
    ap.add_argument("--identity", required=True, metavar="NAME", help="a robot's name, sim, operator, observer or router")
    ap.add_argument("--connect", action="append", metavar="EP",
                    help="endpoint to connect to (default: the fleet's, network.connect or network.listen)")
    ap.add_argument("--listen", action="append", metavar="EP", help="peer/router mode: where to listen "
                    "(default tls/127.0.0.1:0 for a peer)")
    ap.add_argument("--mode", choices=("peer", "client", "router"), default=None,
                    help="Zenoh mode (default: the fleet's network.mode)")
    args = parse_args(ap, argv)
    if isinstance(args, int):
        return args
    cfg = load(args.fleet)
    if cfg.security.mode != "mtls":
        raise ConfigError(security.with_lines(args.fleet, [(
            "security.mode", f"is {cfg.security.mode!r}: set mode = \"mtls\" (and run `fleet secure init`) "
                             "for a secure fleet")]))
    mode = args.mode or cfg.network.mode
    try:
        connect = tuple(tls_endpoint(e) for e in (args.connect or security.fleet_connect(cfg)))
        listen = tuple(tls_endpoint(e) for e in (args.listen or (("tls/127.0.0.1:0",) if mode != "client" else ())))
    except ValueError as e:
        print(f"fleet secure zenoh-config: {e}", file=sys.stderr)
        return 2
    net = security.secure_net(cfg, args.fleet, args.identity, NetConfig(mode=mode, listen=listen, connect=connect))
    text = json.dumps(config_dict(net), indent=2)
    print(f"// Zenoh config: identity {args.identity!r} of {os.path.abspath(args.fleet)}\n"
          f"// (fleet secure zenoh-config); the key file it names is a secret\n{text}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
