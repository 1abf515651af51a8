"""Build the mrslam image where no image registry is reachable (docker/README.md).

Two pieces, both used by the compose test (tests/integration/test_docker_compose.py):

* **A base image made here.** ``debootstrap`` of a minimal Debian bookworm with python3,
  python3-pip and python3-venv (bookworm's python3 is 3.11, as in python:3.11-slim), from the
  Debian mirror this machine's apt is configured with (read from /etc/apt/sources.list and
  sources.list.d at run time), then ``docker import``. Tagged by the hash of its recipe
  (``mrslam-local-base:bookworm-<hash>``) and kept in the daemon, so it is made once per
  machine (per fresh CI machine: once per run) and reused after.
* **This machine's pip configuration inside the build.** ``pip_layer`` puts a pip.conf on
  top of the base: the options of ``pip config list`` (files and PIP_* variables) with every
  file they name (CA bundle, constraints) copied into the layer, and every local folder or
  ``file://`` index served read-only over HTTP on 127.0.0.1 while the build runs (the build
  runs on the host network, so it sees the host's loopback). The Dockerfile is unchanged:
  only its ``BASE`` build argument points at that layer.

    python docker/local_base.py base                  # make (or find) the base; print its tag
    python docker/local_base.py build -t mrslam:local  # the image, on that base, pip as here

Exit status: 0 ok, 1 failure (the tool's message says which step), 2 bad arguments.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import http.server
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import urllib.parse
from pathlib import Path

SUITE = "bookworm"
VARIANT = "minbase"
PACKAGES = ("python3", "python3-pip", "python3-venv")
BASE_REPO = "mrslam-local-base"
LABEL = "org.mrslam.local-base"
# What the base is made from; its hash is the tag. Change RECIPE_VERSION when the steps change.
RECIPE_VERSION = 1
LAYER_DIR = "/etc/mrslam-build-pip"      # where the pip layer keeps the files its pip.conf names
ROOT = Path(__file__).resolve().parents[1]


class BuildError(RuntimeError):
    """A step failed; the message says which and why."""


def run(cmd: list[str], *, env: dict | None = None, timeout: float = 900, input_: bytes | None = None,
        check: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run(cmd, env=env, capture_output=True, timeout=timeout, input=input_)
    if check and r.returncode != 0:
        tail = (r.stderr or r.stdout).decode(errors="replace")[-3000:]
        raise BuildError(f"{shlex.join(cmd)} exited {r.returncode}:\n{tail}")
    return r


# ------------------------------------------------------------------ the Debian mirror
def _deb822_stanzas(text: str):
    stanza: dict[str, str] = {}
    key = None
    for line in text.splitlines() + [""]:
        if line.startswith("#"):
            continue
        if not line.strip():
            if stanza:
                yield stanza
            stanza, key = {}, None
        elif line[0] in " \t" and key:
            stanza[key] += " " + line.strip()
        elif ":" in line:
            key, _, value = line.partition(":")
            key = key.strip().lower()
            stanza[key] = value.strip()


def apt_mirror(suite: str = SUITE, etc: Path = Path("/etc/apt")) -> str:
    """The URI of the first ``deb`` source with ``suite`` and component ``main`` in this
    machine's apt configuration (one-line ``.list`` files and deb822 ``.sources`` files)."""
    files = [etc / "sources.list"] + sorted((etc / "sources.list.d").glob("*.list")) \
        + sorted((etc / "sources.list.d").glob("*.sources"))
    for f in files:
        if not f.is_file():
            continue
        text = f.read_text(errors="replace")
        if f.suffix == ".sources":
            for st in _deb822_stanzas(text):
                if st.get("enabled", "yes").lower() == "no" or "deb" not in st.get("types", "").split():
                    continue
                if suite in st.get("suites", "").split() and "main" in st.get("components", "").split():
                    return st["uris"].split()[0]
        else:
            for line in text.splitlines():
                line = re.sub(r"\[[^]]*\]", "", line.split("#", 1)[0]).split()
                if len(line) >= 4 and line[0] == "deb" and line[2] == suite and "main" in line[3:]:
                    return line[1]
    raise BuildError(f"no apt source for Debian {suite} (main) in {etc}/sources.list or sources.list.d: "
                     "debootstrap needs the mirror apt uses")


# ------------------------------------------------------------------ the base image
def base_tag() -> str:
    recipe = {"suite": SUITE, "variant": VARIANT, "packages": PACKAGES, "version": RECIPE_VERSION}
    h = hashlib.sha256(json.dumps(recipe, sort_keys=True).encode()).hexdigest()[:12]
    return f"{BASE_REPO}:{SUITE}-{h}"


def image_exists(tag: str, env: dict | None = None) -> bool:
    return run(["docker", "image", "inspect", tag], env=env, check=False).returncode == 0


def ensure_base(env: dict | None = None, log=print) -> tuple[str, float]:
    """The base image's tag, made now if the daemon does not have it; and the seconds spent."""
    tag = base_tag()
    if image_exists(tag, env):
        return tag, 0.0
    for tool in ("debootstrap", "docker"):
        if shutil.which(tool) is None:
            raise BuildError(f"{tool} is not installed (Debian package {'debootstrap' if tool == 'debootstrap' else 'docker.io'})")
    mirror = apt_mirror()
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="mrslam-base-", dir="/var/tmp") as tmp:
        rootfs = Path(tmp) / "rootfs"
        log(f"debootstrap {SUITE} ({VARIANT} + {', '.join(PACKAGES)}) from {mirror}")
        run(["debootstrap", f"--variant={VARIANT}", f"--include={','.join(PACKAGES)}", SUITE, str(rootfs), mirror],
            timeout=1200)
        # what an image does not need: downloaded .debs, package lists
        for sub in ("var/cache/apt/archives", "var/lib/apt/lists"):
            for p in (rootfs / sub).glob("*"):
                if p.is_file():
                    p.unlink()
        for p in (rootfs / "var/cache/apt").glob("*.bin"):
            p.unlink()
        tar = subprocess.Popen(["tar", "-C", str(rootfs), "--numeric-owner", "-c", "."], stdout=subprocess.PIPE)
        imp = subprocess.Popen(["docker", "import", "-c", 'CMD ["python3"]', "-c", f"LABEL {LABEL}={SUITE}",
                                "-m", f"debootstrap {SUITE} {VARIANT} + {' '.join(PACKAGES)}", "-", tag],
                               env=env, stdin=tar.stdout, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        tar.stdout.close()
        _, err = imp.communicate(timeout=600)
        if tar.wait(timeout=60) != 0 or imp.returncode != 0:
            raise BuildError(f"tar | docker import {tag} failed (tar {tar.returncode}, import {imp.returncode}): "
                             f"{err.decode(errors='replace')[-2000:]}")
    return tag, time.monotonic() - t0


# ------------------------------------------------------------------ pip as configured here
def host_pip_config(python: str = sys.executable) -> dict[str, dict[str, str]]:
    """This machine's effective pip options, section -> key -> value: ``pip config list``
    (configuration files, then PIP_* environment variables, which take precedence, into
    ``global``)."""
    r = run([python, "-m", "pip", "config", "list"])
    conf: dict[str, dict[str, str]] = {}
    env: dict[str, str] = {}
    for line in r.stdout.decode().splitlines():
        m = re.match(r"^(.*?)\.([A-Za-z0-9_-]+)='(.*)'$", line.strip())
        if not m:
            continue
        section, key, value = m.groups()
        if section == ":env:":
            env[key] = value
        else:
            conf.setdefault(section, {})[key] = value
    conf.setdefault("global", {}).update(env)
    return conf


class _LoopbackFiles(http.server.ThreadingHTTPServer):
    daemon_threads = True


def _handler(roots: list[str]):
    class Handler(http.server.SimpleHTTPRequestHandler):
        def translate_path(self, path: str) -> str:
            p = os.path.realpath(urllib.parse.unquote(urllib.parse.urlsplit(path).path))
            if any(p == r or p.startswith(r.rstrip("/") + "/") for r in roots):
                return p
            return "/nonexistent-outside-the-served-folders"

        def do_PUT(self):  # noqa: N802 - read-only
            self.send_error(405)

        def log_message(self, *a) -> None:
            pass

    return Handler


def rewrite_pip_config(conf: dict[str, dict[str, str]], base_url: str, layer_dir: str = LAYER_DIR):
    """(pip.conf text, {layer path: host file}, folders to serve): every existing file a
    value names is copied into ``layer_dir``; every local folder or ``file://`` URL becomes
    ``base_url`` + its path (served read-only, with its parent folder: a file index's pages
    link to ``../../files/...``)."""
    copies: dict[str, str] = {}
    serve: set[str] = set()
    out = []
    for section, items in conf.items():
        out.append(f"[{section}]")
        for key, value in items.items():
            words = []
            for w in value.split():
                path = urllib.parse.unquote(urllib.parse.urlsplit(w).path) if w.startswith("file://") else w
                if os.path.isabs(path) and os.path.isdir(path):
                    real = os.path.realpath(path)
                    serve.add(os.path.dirname(real) if w.startswith("file://") else real)
                    words.append(base_url + urllib.parse.quote(real) + "/")
                elif os.path.isabs(path) and os.path.isfile(path):
                    dest = f"{layer_dir}/{len(copies)}-{os.path.basename(path)}"
                    copies[dest] = path
                    words.append(dest)
                else:
                    words.append(w)
            out.append(f"{key} = {' '.join(words)}")
        out.append("")
    return "\n".join(out), copies, sorted(serve)


@contextlib.contextmanager
def pip_layer(base: str, tag: str, env: dict | None = None, log=print):
    """An image ``tag`` = ``base`` + this machine's pip configuration; the local folders it
    names are served on 127.0.0.1 until the block ends; then the image is removed."""
    conf = host_pip_config()
    server = _LoopbackFiles(("127.0.0.1", 0), _handler([]))
    base_url = f"http://127.0.0.1:{server.server_address[1]}"
    text, copies, serve = rewrite_pip_config(conf, base_url)
    server.RequestHandlerClass = _handler(serve)
    thread = threading.Thread(target=server.serve_forever, name="pip-files", daemon=True)
    thread.start()
    try:
        with tempfile.TemporaryDirectory(prefix="mrslam-pip-layer-") as ctx:
            ctx_p = Path(ctx)
            (ctx_p / "files").mkdir()
            for dest, src in copies.items():
                shutil.copyfile(src, ctx_p / "files" / Path(dest).name)
            (ctx_p / "pip.conf").write_text(text)
            (ctx_p / "Dockerfile").write_text(
                f"FROM {base}\nCOPY files/ {LAYER_DIR}/\nCOPY pip.conf /etc/pip.conf\n")
            log(f"pip layer {tag}: {len(copies)} files copied, serving {', '.join(serve) or 'nothing'} on {base_url}")
            run(["docker", "build", "-q", "-t", tag, ctx], env=env)
        try:
            yield tag
        finally:
            run(["docker", "rmi", tag], env=env, check=False)
    finally:
        server.shutdown()
        server.server_close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="docker/local_base.py", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("base", help="make (or find) the local Debian base image; print its tag")
    b = sub.add_parser("build", help="build docker/Dockerfile on the local base with this machine's pip configuration")
    b.add_argument("-t", "--tag", default="mrslam:local", help="the image's tag (default mrslam:local)")
    try:
        args = ap.parse_args(argv)
    except SystemExit as e:
        return 2 if e.code else 0
    log = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    try:
        base, secs = ensure_base(log=log)
        log(f"base {base}" + (f" made in {secs:.0f} s" if secs else " (cached)"))
        if args.cmd == "base":
            print(base)
            return 0
        with pip_layer(base, f"{BASE_REPO}-pip:{os.getpid()}", log=log) as layer:
            t0 = time.monotonic()
            subprocess.run(["docker", "build", "--network", "host", "--build-arg", f"BASE={layer}",
                            "-f", str(ROOT / "docker" / "Dockerfile"), "-t", args.tag, str(ROOT)], check=True)
            log(f"{args.tag} built in {time.monotonic() - t0:.0f} s")
        return 0
    except (BuildError, subprocess.CalledProcessError, subprocess.TimeoutExpired) as e:
        log(f"docker/local_base.py: {e}")
        return 1


if __name__ == "__main__":
    sys.exit(main())
