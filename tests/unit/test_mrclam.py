"""datasets.mrclam: parsing of the real Dataset 1 files and of a synthetic directory."""

import os

import numpy as np
import pytest
from testkit import DATASET1, ROOT, need_data

from datasets import mrclam
from fleetlib.se2 import between


@pytest.fixture(scope="module")
def ds1():
    return mrclam.load(DATASET1)


@need_data
def test_barcodes_and_swapped_landmarks(ds1):
    assert ds1.barcodes[5] == 1 and ds1.barcodes[14] == 2 and ds1.barcodes[63] == 20
    assert "swapped" in os.path.basename(ds1.landmark_file) and ds1.stats["swapped_landmark_file"]
    assert sorted(ds1.landmarks) == list(range(6, 21))
    plain = {int(r[0]): r[1:3] for r in np.loadtxt(os.path.join(DATASET1, "Landmark_Groundtruth.dat"), comments="#")}
    assert np.allclose(ds1.landmarks[11], plain[17]) and np.allclose(ds1.landmarks[17], plain[11])
    assert np.allclose(ds1.landmarks[6], plain[6])


@need_data
def test_unknown_barcodes_counted_and_robot_measurements_separated(ds1):
    st = ds1.stats["robots"]
    assert st["robot3"]["unknown_barcodes"] == [43] and st["robot3"]["unknown_barcode_rows"] == 2
    assert ds1.stats["unknown_barcode_rows"] == sum(v["unknown_barcode_rows"] for v in st.values()) >= 2
    raw = np.loadtxt(os.path.join(DATASET1, "Robot1_Measurement.dat"), comments="#")
    n_robot_rows = int(np.isin(raw[:, 1], [5, 14, 41, 32, 23]).sum())
    r1 = ds1.robots["robot1"]
    assert sum(len(s.robots) for s in r1.scans) == n_robot_rows == st["robot1"]["robot_measurements"]
    for s in r1.scans:
        assert all(1 <= j <= 5 for j, _, _ in s.robots) and all(6 <= j <= 20 for j, _, _ in s.landmarks)
        assert len({j for j, _, _ in s.landmarks}) == len(s.landmarks)
    # first row of the file: barcode 90 -> subject 16, range 2.148, bearing 0.025
    first = r1.scans[0]
    assert first.t == pytest.approx(1248272276.038 - ds1.t0_unix, abs=1e-6)
    assert (16, 2.148, 0.025) in [(j, round(r, 3), round(b, 3)) for j, r, b in first.landmarks]


@need_data
def test_common_time_base_and_clean_odometry(ds1):
    assert min(r.t_start for r in ds1.robots.values()) == pytest.approx(0.0, abs=1e-9)
    for r in ds1.robots.values():
        assert np.all(np.diff(r.odom_t) > 0)
        assert r.odom_pose.shape == (len(r.odom_t), 3) and np.allclose(r.odom_pose[0], 0.0)
    assert ds1.stats["robots"]["robot3"]["odometry_duplicate_stamps"] == 22


@need_data
def test_odometry_integration_matches_groundtruth_over_60s(ds1):
    """Dead reckoning from the velocity commands: over the first 60 s (~3-4 m of travel) the
    odometry track stays within 0.5 m of the groundtruth displacement (a ~15 % speed tracking
    error over ~4 m, bounded by the observed 0.17-0.37 m) and its path length within 20 %."""
    for r in ds1.robots.values():
        ts = r.t_start + np.arange(0.0, 60.01, 0.5)
        O = r.odom_poses_at(ts)
        G = np.array([between(r.start_pose, g) for g in r.truth_at(ts)])
        err = np.hypot(*(O[:, :2] - G[:, :2]).T)
        assert err.max() < 0.5, (r.name, err.max())
        lo = np.sum(np.hypot(*np.diff(O[:, :2], axis=0).T))
        lg = np.sum(np.hypot(*np.diff(G[:, :2], axis=0).T))
        assert abs(lo - lg) < 0.2 * lg, (r.name, lo, lg)


@need_data
def test_odom_pose_at_is_the_held_command_arc(ds1):
    r = ds1.robots["robot2"]
    k = 1000
    t = 0.5 * (r.odom_t[k] + r.odom_t[k + 1])
    assert np.allclose(r.odom_pose_at(t), mrclam.arc(r.odom_pose[k], r.odom_u[k], t - r.odom_t[k]))
    assert np.allclose(r.odom_pose_at(r.odom_t[k + 1]), r.odom_pose[k + 1], atol=1e-9)
    assert np.allclose(r.odom_pose_at(r.odom_t[0] - 5.0), 0.0)


def test_integrate_and_increment_roundtrip():
    rng = np.random.default_rng(0)
    t = np.cumsum(rng.uniform(0.005, 0.02, 300))
    u = np.column_stack([rng.uniform(-0.1, 0.2, 300), rng.uniform(-0.6, 0.6, 300)])
    P = mrclam.integrate(t, u)
    Q = np.zeros_like(P)
    for k in range(1, len(t)):
        Q[k] = mrclam.arc(Q[k - 1], u[k - 1], t[k] - t[k - 1])
    assert np.allclose(P, Q, atol=1e-9)
    for k in range(1, 50):
        dt = t[k] - t[k - 1]
        v, w = mrclam.increment_to_control(between(P[k - 1], P[k]), dt)
        assert v == pytest.approx(u[k - 1, 0], abs=1e-9) and w == pytest.approx(u[k - 1, 1], abs=1e-9)


def test_clean_odometry_sorts_and_collapses_duplicates():
    raw = np.array([[0.0, 0.1, 0.0], [0.02, 0.2, 0.0], [0.01, 0.3, 0.0], [0.02, 0.4, 0.1], [2.0, 0.0, 0.0]])
    t, u, info = mrclam.clean_odometry(raw)
    assert list(t) == [0.0, 0.01, 0.02, 2.0]
    assert np.allclose(u[2], [0.4, 0.1])  # the last command of a repeated stamp
    assert info["odometry_non_monotonic"] == 1 and info["odometry_duplicate_stamps"] == 1
    assert info["odometry_gaps"] == 1


def _write(path, header_lines, rows):
    with open(path, "w") as fh:
        for h in header_lines:
            fh.write(f"# {h}\n")
        for r in rows:
            fh.write(" \t".join(str(v) for v in r) + "\n")


def _synthetic(d):
    """Three robots, other barcodes, no swapped file: nothing specific to Dataset 1."""
    bc = [(1, 11), (2, 12), (3, 13), (4, 21), (5, 22)]
    _write(d / "Barcodes.dat", ["a", "b", "c", "d"], bc)
    _write(d / "Landmark_Groundtruth.dat", ["a", "b", "c", "d"], [(4, 1.0, 2.0, 0, 0), (5, -1.0, 0.5, 0, 0)])
    T0 = 1.0e9
    for s in (1, 2, 3):
        odo = [(T0 + s + 0.01 * k, 0.1, 0.0) for k in range(200)] + [(T0 + s + 0.5, 0.1, 0.0)]
        _write(d / f"Robot{s}_Odometry.dat", ["a", "b", "c", "d"], odo)
        mea = [(T0 + s + 0.5, 21, 2.0, 0.1), (T0 + s + 0.5, 22, 3.0, -0.2), (T0 + s + 0.5, 12 if s != 2 else 11, 1.0, 0.0),
               (T0 + s + 0.7, 99, 1.0, 0.0), (T0 + s + 0.9, 21, 2.1, 0.1), (T0 + s + 0.9, 21, 2.2, 0.1)]
        _write(d / f"Robot{s}_Measurement.dat", ["a", "b", "c", "d"], mea)
        gt = [(T0 + 0.02 * k, 0.1 * 0.02 * k, 0.0, 0.0) for k in range(300)]
        _write(d / f"Robot{s}_Groundtruth.dat", ["a", "b", "c", "d", "e"], gt)
    return T0


def test_synthetic_directory_generic(tmp_path):
    """Three robots, other barcodes, no swapped file: nothing specific to Dataset 1."""
    d = tmp_path
    T0 = _synthetic(d)
    ds = mrclam.load(str(d))
    assert sorted(ds.robots) == ["robot1", "robot2", "robot3"]
    assert ds.stats["swapped_landmark_file"] is False and sorted(ds.landmarks) == [4, 5]
    assert ds.t0_unix == T0 + 1
    r = ds.robots["robot1"]
    assert r.scans[0].landmarks == ((4, 2.0, 0.1), (5, 3.0, -0.2)) and r.scans[0].robots == ((2, 1.0, 0.0),)
    assert ds.stats["robots"]["robot1"]["unknown_barcode_rows"] == 1
    assert ds.stats["robots"]["robot1"]["repeated_in_scan"] == 1
    assert ds.robots["robot2"].scans[0].robots == ((1, 1.0, 0.0),)
    assert np.allclose(r.start_pose, [0.1, 0.0, 0.0], atol=1e-9)  # truth at robot1 first odometry stamp (1 s in)
    sub = mrclam.load(str(d), robots=[2])
    assert list(sub.robots) == ["robot2"] and sub.t0_unix == T0 + 2
    with pytest.raises(mrclam.DatasetError):
        mrclam.load(str(d), robots=[7])
    with pytest.raises(mrclam.DatasetError):
        mrclam.load(str(d / "missing"))


def test_pure_cores_import_without_zenoh():
    import subprocess
    import sys

    code = ("import sys; sys.modules['zenoh'] = None\n"
            "import datasets.mrclam, datasets.offline, robot_agent.gating, fleet.evaluate\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 0, p.stderr


def test_cli_bad_input_exits_2(tmp_path, capsys):
    """On a synthetic dataset directory (no skip when Dataset 1 is missing)."""
    from fleet import cli

    assert cli.main(["dataset", "mrclam", str(tmp_path / "missing"), "--offline", "--run-dir", str(tmp_path / "r")]) == 2
    d = tmp_path / "ds"
    d.mkdir()
    _synthetic(d)
    capsys.readouterr()
    for bad, needle in ((["--robots", "9"], "robot"), (["--speed", "0"], "speed"), (["--robots", "a,b"], "robots")):
        assert cli.main(["dataset", "mrclam", str(d), "--offline", *bad, "--run-dir", str(tmp_path / "r")]) == 2, bad
        assert needle in capsys.readouterr().err.lower(), bad


@need_data
def test_window_is_a_recording_of_its_own(ds1):
    """mrclam.window: t0 moves to the window's start, the odometry is re-integrated from the
    window's first command, the start pose is the groundtruth there, and every stamp (scans,
    groundtruth) moves with t0, so truth and measurements stay aligned."""
    w = mrclam.window(ds1, 600.0, 60.0)
    assert w.t0_unix == pytest.approx(ds1.t0_unix + 600.0)
    assert w.stats["window_start_s"] == 600.0 and w.stats["window_duration_s"] == 60.0
    for name, r in w.robots.items():
        o = ds1.robots[name]
        assert 0.0 <= r.t_start < 1.5 and r.odom_t[-1] <= 60.0 and np.allclose(r.odom_pose[0], 0.0)
        assert np.allclose(r.start_pose, o.truth_at([600.0 + r.t_start])[0])
        assert np.allclose(r.truth_at([10.0, 30.0]), o.truth_at([610.0, 630.0]))
        src = [s for s in o.scans if 600.0 + r.t_start <= s.t <= 660.0]
        assert [s.t + 600.0 for s in r.scans] == pytest.approx([s.t for s in src])
        assert [s.landmarks for s in r.scans] == [s.landmarks for s in src]
        # the re-integrated odometry is the original's increments from the window's first stamp
        k0 = int(np.searchsorted(o.odom_t, 600.0 + r.t_start))
        k1 = k0 + len(r.odom_t) - 1
        assert np.allclose(r.odom_pose[-1], between(o.odom_pose[k0], o.odom_pose[k1]), atol=1e-9)
    again = mrclam.window_of(ds1, w.stats)
    assert again.t0_unix == w.t0_unix and [len(r.scans) for r in again.robots.values()] == \
        [len(r.scans) for r in w.robots.values()]
    c = mrclam.window(ds1, 0.0, 60.0)
    assert c.stats["cropped_s"] == 60.0 and c.t0_unix == ds1.t0_unix
    with pytest.raises(mrclam.DatasetError, match="fewer than 2 odometry stamps"):
        mrclam.window(ds1, 5000.0)
