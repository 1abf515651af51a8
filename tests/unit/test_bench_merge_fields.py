"""`fleet bench merge` and `fleet bench seif` on tiny maps: the JSON's fields and their meaning
(the figures themselves are the benchmark's job, not a test's)."""

import json
import subprocess
import sys

import numpy as np

from merger import posterior
from merger.bench import time_case
from robot_agent import bench as seif_bench


def test_two_robot_posteriors_share_half_their_landmarks_in_their_own_frames():
    a, b, T = seif_bench.two_robot_posteriors(40)
    assert len(a.ids) == len(b.ids) == 40
    assert len(np.intersect1d(a.ids, b.ids)) == 20
    assert (a.frame, b.frame) == ("a/start", "b/start")
    # what an agent publishes: the exact mean of its information form
    for p in (a, b):
        np.testing.assert_allclose(p.Omega @ p.mu, p.xi, rtol=0, atol=1e-9 * np.abs(p.xi).max())
        posterior.validate(p)
    assert np.hypot(T[0], T[1]) > 1.0  # b starts elsewhere


def test_time_case_reports_every_figure_of_one_merge():
    a, b, T = seif_bench.two_robot_posteriors(40)
    c = time_case(a, b, T, repeats=1)
    for k in ("align_ms", "fuse_ms", "encode_ms", "decode_ms", "wire_bytes_per_landmark"):
        assert c[k] > 0.0, k
    assert c["landmarks"] == 40 and c["common"] == 20 and c["fused_landmarks"] == 60
    # the wire figures are the packed form's, the form agents exchange; the contract's beside
    from merger import packed
    assert c["wire_bytes"] == len(packed.pack(b)[0]) and c["wire_dtype"] == "f4"
    assert c["wire_bytes_per_landmark"] == c["wire_bytes"] / 40
    assert c["contract_wire_bytes_per_landmark"] == posterior.encoded_size(b) / 40
    assert c["contract_wire_bytes_per_landmark"] > 2 * c["wire_bytes_per_landmark"]
    assert 0.99 < c["packed_variance_ratio_min"] <= c["packed_variance_ratio_max"] < 1.01
    assert c["fuse_with_marginals_ms"] >= c["fuse_ms"] * 0.5


def test_cli_bench_merge_and_seif_print_one_json_object():
    out = subprocess.run([sys.executable, "-m", "fleet", "bench", "merge", "--json", "--counts", "30",
                          "--repeats", "1"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    assert [c["landmarks"] for c in d["cases"]] == [30]
    s = seif_bench.run(counts=(10, 40), ekf_max=40, timed_steps=10)
    assert set(s["ratios"]) == {"ekf_over_seif_at_10", "ekf_over_seif_at_40", "ekf10_over_seif40"}
    assert s["ratios"]["ekf10_over_seif40"] == s["ekf"]["10"]["step_ms"] / s["seif"]["40"]["step_ms"]
