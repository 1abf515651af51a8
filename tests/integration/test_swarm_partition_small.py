"""`fleet bench swarm` small: 8 real agents on 2 network-namespace hosts, a Zenoh router each,
the link between the hosts cut for 10 s and healed. Needs root and iproute2 (skipped
otherwise); the namespaces (mrs-sw-*) are removed at the end."""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]


def _namespaces() -> list[str]:
    return [ln.split()[0] for ln in subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.splitlines()
            if ln.strip()]


@pytest.mark.slow
@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("ip") is None, reason="needs root and iproute2")
def test_partition_heals_without_restart_or_lost_map(tmp_path):
    before = set(_namespaces())
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.run([sys.executable, "-m", "fleet", "bench", "swarm", "--agents", "8", "--hosts", "2",
                        "--duration", "45", "--partition", "15:25", "--json", "--keep", str(tmp_path)],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=400)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "links between hosts down" in p.stderr and "links up again" in p.stderr
    out = json.loads(p.stdout)
    assert {"agents", "hosts", "consensus_time_s", "bus_bytes_per_agent_per_s", "router_bytes_per_s",
            "merged_rmse_m_max", "agent_restarts", "partition"} <= set(out)
    assert out["agents"] == 8 and out["hosts"] == 2 and out["merged_maps"] == 8
    assert out["without_merged_map"] == {}                      # host 0 got every agent's merged map
    part = out["partition"]
    assert part["cut_s"] == 15.0 and part["heal_s"] == 25.0
    assert part["merges_during_cut"] >= 1                     # each side kept merging on its own
    assert part["reconsensus_s"] is not None and 0 < part["reconsensus_s"] <= 20.0   # consensus again after the heal
    # the routers' link back within seconds: an observer that pulled every robot's BLOCK
    # cmd_vel across the cut link stalled the routers ("Unable to push non droppable network
    # message ... Closing transport"), and the heal took 13 s with 4 hosts
    assert part["relinked_s"] is not None and part["relinked_s"] <= 5.0
    assert out["agent_restarts"] == 0 and out["lost_maps"] == 0
    assert out["consensus_time_s"] is not None and out["consensus_time_s"] < 15.0
    assert out["merged_rmse_m_max"] < 0.2
    # merge turns (slam.merge_turns): each round one member computes and the others adopt its
    # consensus, so every agent left rounds to others and took more maps than it computed (all
    # eight computing every round: about 21 merges each and no adoption)
    assert out["merge_turns"] is True and out["turns_left_per_agent"] > 0
    assert out["adoptions_per_agent"] >= 2 and out["merges_per_agent"] < out["adoptions_per_agent"]
    # most adoptions are the computing member's exact view of the agent (measured: 90 %), the
    # rest copies from peers that only adopted, re-expressed
    assert out["views_adopted_per_agent"] >= 0.5 * out["adoptions_per_agent"]
    # eight agents keep up with their input: their filters are within a few steps of the clock
    lag = out["agent_lag_s"]
    assert lag["median"] is not None and 0.0 <= lag["median"] <= lag["max"] < 5.0
    assert out["router_bytes_per_s"] > out["inter_host_bytes_per_s"] > 0
    assert not {ns for ns in _namespaces() if ns.startswith("mrs-sw-")} - before   # cleaned up
