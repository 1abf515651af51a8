"""docker/ for real: the image builds, the compose fleet of the default fleet.toml runs, both
agents map and merge, and an agent container that crashes is restarted by Docker and restores
its map from the checkpoint volume. No image registry: the base image is made here from
Debian packages (docker/local_base.py) and pip in the build uses this machine's pip
configuration. Every container is on the host network with every endpoint on 127.0.0.1, and
a daemon the test starts has no bridge and no iptables rules, so no traffic leaves loopback.

Skipped, with the reason, only when Docker cannot run here (not root, no dockerd/compose/
debootstrap, or a daemon that does not start). Leaves nothing behind but the cached base
image (docker/README.md says where and why); stops the daemon only if it started it.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from testkit import ROOT, free_port, wait_for

from fleetlib import bus, keys, msgs
from fleetlib.errors import NotAnswering

sys.path.insert(0, str(ROOT / "docker"))

import compose_from_fleet  # noqa: E402
import local_base  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.timeout(1800)]

RUN_DIR = Path("/run/mrslam-test-docker")          # socket, pidfile, exec-root of a daemon we start
DATA_ROOT = Path("/var/lib/mrslam-test-docker")     # its images (the cached base) and volumes
LOCK = Path("/run/mrslam-test-docker.lock")         # one compose test per machine at a time
VICTIM = "turtlebot2"
TOL_M = 1e-9       # restored landmark means vs the last map before the crash (a static map)


def log(msg: str) -> None:
    print(f"[docker test {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def free_ports(n: int) -> list[int]:
    ports: list[int] = []
    while len(ports) < n:
        if (p := free_port()) not in ports:
            ports.append(p)
    return ports


def sh(cmd: list[str], env: dict, timeout: float = 120, check: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    if check and r.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} exited {r.returncode}:\n{(r.stderr or r.stdout)[-4000:]}")
    return r


def docker_answers(env: dict) -> str | None:
    try:
        r = subprocess.run(["docker", "info", "--format", "{{.ServerVersion}}"], env=env, capture_output=True,
                           text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return r.stdout.strip() if r.returncode == 0 and r.stdout.strip() else None


class OwnDaemon:
    """dockerd with no bridge and no iptables rules, its own socket, pidfile and exec-root
    under RUN_DIR and its data-root in DATA_ROOT."""

    def __init__(self, log_path: Path) -> None:
        self.log_path = log_path
        self.sock = RUN_DIR / "docker.sock"
        self.pidfile = RUN_DIR / "dockerd.pid"
        self.env = {**os.environ, "DOCKER_HOST": f"unix://{self.sock}"}
        self.proc: subprocess.Popen | None = None

    def start(self) -> str:
        if docker_answers(self.env):        # left by an earlier run of this test: ours to stop
            log(f"reusing the test's own dockerd on {self.sock}")
            return "reused"
        RUN_DIR.mkdir(parents=True, exist_ok=True)
        DATA_ROOT.mkdir(parents=True, exist_ok=True)
        cmd = [shutil.which("dockerd"), "--bridge=none", "--iptables=false", "--data-root", str(DATA_ROOT),
               "--exec-root", str(RUN_DIR / "exec"), "--pidfile", str(self.pidfile), "-H", f"unix://{self.sock}"]
        log("starting " + " ".join(cmd))
        self.proc = subprocess.Popen(cmd, stdout=open(self.log_path, "ab"), stderr=subprocess.STDOUT,
                                     start_new_session=True)
        end = time.monotonic() + 60
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                return ""
            if docker_answers(self.env):
                return "started"
            time.sleep(0.3)
        return ""

    def log_tail(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-2000:]
        except OSError:
            return ""

    def stop(self) -> None:
        pid = self.proc.pid if self.proc else int(self.pidfile.read_text()) if self.pidfile.exists() else None
        if pid is not None:
            self._terminate(pid)
        # what dockerd leaves in its exec-root: the host network's namespace bind mount
        with open("/proc/self/mounts") as f:
            mounts = [line.split()[1] for line in f]
        for m in sorted((m for m in mounts if m.startswith(str(RUN_DIR) + "/")), reverse=True):
            subprocess.run(["umount", m], capture_output=True, timeout=30)
        shutil.rmtree(RUN_DIR, ignore_errors=True)

    def _terminate(self, pid: int) -> None:
        try:
            os.kill(pid, signal.SIGTERM)
        except ProcessLookupError:
            return
        end = time.monotonic() + 60
        while time.monotonic() < end:
            if self.proc is not None and self.proc.poll() is not None:
                return
            if self.proc is None and not Path(f"/proc/{pid}").exists():
                return
            time.sleep(0.2)
        log("dockerd did not stop within 60 s: SIGKILL, and its containerd")
        os.kill(pid, signal.SIGKILL)
        cpid = RUN_DIR / "exec" / "containerd" / "containerd.pid"
        if cpid.exists():
            try:
                os.kill(int(cpid.read_text()), signal.SIGKILL)
            except (ProcessLookupError, ValueError):
                pass
        if self.proc is not None:
            self.proc.wait(10)


def compose_command(env: dict) -> list[str] | None:
    """``docker compose`` (v2 plugin) when present, else ``docker-compose`` (v1)."""
    if subprocess.run(["docker", "compose", "version"], env=env, capture_output=True).returncode == 0:
        return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    return None


@pytest.fixture(scope="module")
def docker_env(tmp_path_factory):
    missing = [t for t in ("docker", "dockerd", "debootstrap") if shutil.which(t) is None]
    if missing:
        pytest.skip(f"Docker cannot run here: {', '.join(missing)} not installed "
                    "(Debian packages docker.io, debootstrap, docker-compose; .ci/run installs them)")
    if os.geteuid() != 0:
        pytest.skip("Docker cannot run here: starting dockerd and debootstrap need root")
    LOCK.parent.mkdir(parents=True, exist_ok=True)
    lock = open(LOCK, "w")
    wait_for(lambda: _try_lock(lock), 1200, "the machine's other compose test run to finish (lock " + str(LOCK) + ")", poll_s=1)
    daemon = None
    env = dict(os.environ)
    version = docker_answers(env)
    if version:
        log(f"using the running Docker daemon ({version}); it is left running")
    else:
        daemon = OwnDaemon(tmp_path_factory.mktemp("dockerd") / "dockerd.log")
        how = daemon.start()
        if not how:
            tail = daemon.log_tail()
            daemon.stop()
            lock.close()
            pytest.skip(f"Docker cannot run here: dockerd did not start:\n{tail}")
        env = daemon.env
    compose = compose_command(env)
    try:
        if compose is None:
            pytest.skip("Docker cannot run here: neither `docker compose` nor docker-compose is installed")
        log(f"compose: {' '.join(compose)}")
        yield env, compose
    finally:
        if daemon is not None:
            log("stopping the dockerd this test started")
            daemon.stop()
        lock.close()


def _try_lock(f) -> bool:
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except BlockingIOError:
        return False


class Watch:
    """The host's view of the fleet: a Zenoh client of the compose router (multicast off)."""

    def __init__(self, router_ep: str) -> None:
        self.lock = threading.Lock()
        self.maps: dict[str, list[tuple[float, msgs.Map]]] = {}
        self.merged: dict[str, msgs.Merged] = {}
        self.stats: dict[str, msgs.AgentStats] = {}
        self.session = wait_for(lambda: self._open(router_ep), 120, f"the compose router on {router_ep}", poll_s=0.5)
        self.subs = [self.session.declare_subscriber(k, self._on) for k in
                     (keys.ALL_ROBOTS_MAP, keys.ALL_ROBOTS_MERGED, keys.all_robots("stats"))]

    @staticmethod
    def _open(ep: str):
        try:   # a client's open waits (bounded) for its router; NotAnswering after that
            return bus.open_session(bus.NetConfig(mode="client", connect=(ep,)), wait_s=5.0)
        except NotAnswering:
            return None

    def _on(self, sample) -> None:
        k = str(sample.key_expr)
        name, data = keys.robot_of(k), sample.payload.to_bytes()
        with self.lock:
            if k == keys.map_(name):
                self.maps.setdefault(name, []).append((time.monotonic(), msgs.decode(data, msgs.Map)))
            elif k == keys.merged(name):
                self.merged[name] = msgs.decode(data, msgs.Merged)
            elif k == keys.stats(name):
                self.stats[name] = msgs.decode(data, msgs.AgentStats)

    def last_map(self, name: str) -> msgs.Map | None:
        with self.lock:
            m = self.maps.get(name)
            return m[-1][1] if m else None

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()


def means(m: msgs.Map) -> dict[int, tuple[float, float]]:
    return {lm.id: (lm.mean[0], lm.mean[1]) for lm in m.landmarks}


def container(env: dict, project: str, service: str) -> dict:
    r = sh(["docker", "ps", "-aq", "--filter", f"label=com.docker.compose.project={project}",
            "--filter", f"label=com.docker.compose.service={service}"], env)
    ids = r.stdout.split()
    assert len(ids) == 1, f"{service}: containers {ids}"
    return json.loads(sh(["docker", "inspect", ids[0]], env).stdout)[0]


def test_compose_fleet_builds_maps_merges_and_survives_a_crashed_agent(docker_env, tmp_path):
    env, compose = docker_env
    t_start = time.monotonic()
    times: dict[str, float] = {}
    fleet = ROOT / "fleet.toml"
    robots = ["turtlebot1", "turtlebot2"]
    router, sim, *agents = free_ports(2 + len(robots))
    host = compose_from_fleet.HostPorts(router=router, sim=sim, agents=dict(zip(robots, agents)))
    cfile = tmp_path / "compose.yaml"
    cfile.write_text(compose_from_fleet.compose_text(str(fleet), str(fleet), context=str(ROOT), host=host))
    project = f"mrslamtest{os.getpid()}"
    image = f"mrslam-test:{project}"
    cenv = {**env, "MRSLAM_IMAGE": image}
    dc = [*compose, "-p", project, "-f", str(cfile)]
    watch = None
    try:
        t = time.monotonic()
        base, made = local_base.ensure_base(env, log=log)
        times["base_s"] = round(time.monotonic() - t, 1)
        log(f"base {base}: " + (f"made in {made:.0f} s" if made else "cached"))
        t = time.monotonic()
        with local_base.pip_layer(base, f"mrslam-local-base-pip:{project}", env, log=log) as layer:
            # one build: every service runs this image
            sh([*dc, "build", "zenoh-router"], {**cenv, "MRSLAM_BASE": layer}, timeout=1500)
        times["build_s"] = round(time.monotonic() - t, 1)
        log(f"image {image} built in {times['build_s']} s")

        t = time.monotonic()
        sh([*dc, "up", "-d", "--no-build"], cenv, timeout=300)
        watch = Watch(f"tcp/127.0.0.1:{router}")
        # both agents publish maps and merge with each other
        for name in robots:
            wait_for(lambda: (m := watch.last_map(name)) and len(m.landmarks) >= 3, 300, f"{name}'s map with 3 landmarks", poll_s=0.2)
        for name in robots:
            wait_for(lambda: (m := watch.merged.get(name)) and m.merged_with, 300, f"robot/{name}/merged with merged_with", poll_s=0.2)
        other = {robots[0]: robots[1], robots[1]: robots[0]}
        for name in robots:
            assert watch.merged[name].merged_with == [other[name]]
            st = wait_for(lambda: (x := watch.stats.get(name)) and x.merges >= 1 and x, 30,
                          f"robot/{name}/stats counting a merge")
            assert st.restored_from_checkpoint is False
        times["to_merged_s"] = round(time.monotonic() - t, 1)
        log(f"both agents mapped and merged {times['to_merged_s']} s after up")

        # the simulator stops (SIGTERM: status 143); the maps become static
        sh([*dc, "stop", "-t", "30", "sim"], cenv, timeout=90)
        st = container(env, project, "sim")["State"]
        assert st["Status"] == "exited" and st["ExitCode"] == 143, st

        def static_map():
            with watch.lock:
                hist = watch.maps[VICTIM]
                now = time.monotonic()
                recent = [m for tm, m in hist if now - tm <= 4.0]
                span = now - hist[0][0]
            # four seconds of identical maps: the agent's two-second checkpoint holds this map
            return span > 4.0 and len(recent) >= 4 and all(means(m) == means(recent[-1]) for m in recent) \
                and recent[-1]
        before = wait_for(static_map, 60, f"{VICTIM}'s map unchanged for 4 s after the simulator stopped", poll_s=0.2)
        want = means(before)

        # crash the agent: SIGKILL its process. (`docker kill` is a manual stop to Docker,
        # which then does not apply the restart policy; a crash is what restart: on-failure is for.)
        for name in robots:     # nothing crashed so far
            assert container(env, project, f"agent-{name}")["RestartCount"] == 0, f"agent-{name} restarted"
        info = container(env, project, f"agent-{VICTIM}")
        pid, cid = info["State"]["Pid"], info["Id"]
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        assert "agent" in cmdline and VICTIM in cmdline, f"pid {pid} is {cmdline!r}, not the agent"
        with watch.lock:
            watch.maps[VICTIM].clear()
            watch.stats.pop(VICTIM, None)
        t = time.monotonic()
        os.kill(pid, signal.SIGKILL)

        def restarted():
            s = json.loads(sh(["docker", "inspect", cid], env).stdout)[0]
            return s["RestartCount"] >= 1 and s["State"]["Running"] and s["State"]["Pid"] not in (0, pid) and s
        s = wait_for(restarted, 60, f"Docker to restart agent-{VICTIM} (restart: on-failure)", poll_s=0.3)
        assert s["RestartCount"] == 1
        st = wait_for(lambda: (x := watch.stats.get(VICTIM)) and x, 120, f"{VICTIM}'s stats after the restart")
        assert st.restored_from_checkpoint is True
        after = wait_for(lambda: watch.last_map(VICTIM), 60, f"{VICTIM}'s map after the restart")
        times["restart_to_map_s"] = round(time.monotonic() - t, 1)
        got = means(after)
        assert sorted(got) == sorted(want), f"landmarks {sorted(got)} after the restart, {sorted(want)} before"
        err = max(max(abs(got[i][0] - want[i][0]), abs(got[i][1] - want[i][1])) for i in want)
        log(f"restored {len(got)} landmarks, largest mean difference {err:.3g} m, "
            f"{times['restart_to_map_s']} s from the crash to the restored map")
        assert err <= TOL_M, f"restored means differ from the last map before the crash by {err} m"
        assert max(abs(a - b) for a, b in zip(after.pose, before.pose)) <= TOL_M
    except BaseException:
        r = subprocess.run([*dc, "logs", "--no-color", "--tail", "40"], env=cenv, capture_output=True, text=True,
                           timeout=60)
        log("compose logs (last 40 lines per service):\n" + r.stdout[-8000:] + r.stderr[-2000:])
        raise
    finally:
        if watch is not None:
            watch.close()
        t = time.monotonic()
        r = subprocess.run([*dc, "down", "-v", "--rmi", "all", "--remove-orphans", "-t", "20"], env=cenv,
                           capture_output=True, text=True, timeout=300)
        times["down_and_rmi_s"] = round(time.monotonic() - t, 1)
        times["total_s"] = round(time.monotonic() - t_start, 1)
        log(f"times: {json.dumps(times)}")
        assert r.returncode == 0, r.stderr
    # nothing left behind but the cached base image
    label = f"label=com.docker.compose.project={project}"
    assert sh(["docker", "ps", "-aq", "--filter", label], env).stdout.split() == []
    assert sh(["docker", "volume", "ls", "-q", "--filter", label], env).stdout.split() == []
    assert sh(["docker", "network", "ls", "-q", "--filter", label], env).stdout.split() == []
    assert sh(["docker", "image", "inspect", image], env, check=False).returncode != 0, f"{image} left behind"
    left = sh(["docker", "images", "-a", "--format", "{{.Repository}}:{{.Tag}}"], env).stdout.split()
    assert not [x for x in left if x.startswith(("mrslam-test:", "mrslam-local-base-pip:"))], left
