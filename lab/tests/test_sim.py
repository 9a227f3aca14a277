"""Checks of simulated drives: kinematic consistency, vehicle conventions, determinism."""

import dataclasses
import json
import math

import numpy as np
import pytest

from driftless_lab.drive import OSD_CHANNELS, read_drive, write_drive
from driftless_lab.sim import imu, realism, sensors, simulate
from driftless_lab.sim import vehicle as veh_mod


def _yaw(truth):
    qw, qx, qy, qz = truth[:, 4], truth[:, 5], truth[:, 6], truth[:, 7]
    return np.arctan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))


def test_drive_is_valid_and_complete(test_track_drive, tmp_path):
    settings, drive, diag = test_track_drive
    write_drive(tmp_path / "d", drive)
    back = read_drive(tmp_path / "d")
    assert set(back.tables) == {"imu", "osd", "gnss", "correvit", "truth"}
    assert diag["duration_s"] > 150
    truth = back.tables["truth"]
    assert np.all(np.diff(truth[:, 0]) > 0)
    np.testing.assert_allclose(np.linalg.norm(truth[:, 4:8], axis=1), 1.0, atol=1e-6)
    # standstill at the start, for the bias calibration
    rest = truth[:, 0] < settings["standstill_s"] - 1.0
    assert rest.sum() > 2500
    assert np.abs(truth[rest, 8:13]).max() < 1e-3
    speed = np.hypot(truth[:, 11], truth[:, 12])
    assert 0.0 <= speed.max() <= 40.0


@pytest.mark.parametrize("which", ["test_track_drive", "garage_drive"])  # flat, and banked helices on grades
def test_reference_velocity_integrates_to_reference_trajectory(which, request):
    _, drive, _ = request.getfixturevalue(which)
    truth = drive.tables["truth"]
    t, p, v = truth[:, 0], truth[:, 1:4], truth[:, 8:11]
    integrated = p[0] + np.concatenate([np.zeros((1, 3)), np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t)[:, None], 0)])
    assert np.abs(integrated - p).max() < 0.02  # metres, over the whole drive
    # the horizontal-frame target is the ENU velocity seen from the yaw-aligned frame
    yaw = _yaw(truth)
    ve = truth[:, 11] * np.cos(yaw) - truth[:, 12] * np.sin(yaw)
    vn = truth[:, 11] * np.sin(yaw) + truth[:, 12] * np.cos(yaw)
    np.testing.assert_allclose(ve, v[:, 0], atol=1e-5)
    np.testing.assert_allclose(vn, v[:, 1], atol=1e-5)


def test_wheel_speeds_agree_with_yaw_rate_and_track(test_track_drive):
    _, drive, _ = test_track_drive
    osd = drive.tables["osd"]
    truth = drive.tables["truth"]
    track = drive.meta["vehicle"]["track_rear_m"]
    yaw_rate = np.gradient(np.unwrap(_yaw(truth)), truth[:, 0])
    r = np.interp(osd[:, 0], truth[:, 0], yaw_rate)
    speed = np.interp(osd[:, 0], truth[:, 0], truth[:, 11])
    # away from the tyre limit (there, load transfer and drive slip on the rear axle are real
    # effects that the learned sensor has to learn, not a wheel-geometry error)
    turning = (np.abs(r) > 0.05) & (speed > 3.0) & (np.abs(osd[:, 4]) < 4.0)
    assert turning.sum() > 500
    # ISO 8855: turning left (r > 0) the right wheels run on the outside, faster
    from_wheels = (osd[:, 9] - osd[:, 8]) / track  # (rr - rl) / track
    slope = np.polyfit(r[turning], from_wheels[turning], 1)[0]
    assert 0.9 < slope < 1.15  # tyre-load and radius effects make it a little steeper, not different
    assert np.corrcoef(r[turning], from_wheels[turning])[0, 1] > 0.95  # 0.05 km/h quantisation, noise


def test_iso_signs_in_a_left_turn(test_track_drive):
    _, drive, _ = test_track_drive
    osd = drive.tables["osd"]
    left = osd[:, 3] > 0.2  # ESC yaw rate clearly to the left
    assert left.sum() > 100
    assert np.median(osd[left, 2]) > 0  # steering wheel to the left
    assert np.median(osd[left, 4]) > 0  # lateral acceleration to the left (centripetal)
    assert np.median(osd[left, 7] - osd[left, 6]) > 0  # front right faster than front left


def _roll_pitch(truth):
    qw, qx, qy, qz = truth[:, 4], truth[:, 5], truth[:, 6], truth[:, 7]
    roll = np.arctan2(2 * (qw * qx + qy * qz), 1 - 2 * (qx * qx + qy * qy))
    pitch = np.arcsin(np.clip(2 * (qw * qy - qz * qx), -1, 1))
    return roll, pitch


def test_body_roll_and_pitch_follow_iso_8855(test_track_drive):
    """On the (flat) test track the truth attitude is the body on its suspension: it rolls to the
    outside of a turn (left turn: right side down, roll > 0) and pitches nose down braking (> 0)."""
    _, drive, _ = test_track_drive
    truth, osd = drive.tables["truth"], drive.tables["osd"]
    roll, pitch = _roll_pitch(truth)
    t = osd[:, 0]
    r = np.interp(t, truth[:, 0], roll)
    p = np.interp(t, truth[:, 0], pitch)
    v = np.interp(t, truth[:, 0], truth[:, 11])
    left = (osd[:, 4] > 2.0) & (v > 5.0)
    right = (osd[:, 4] < -2.0) & (v > 5.0)
    braking = (osd[:, 5] > 2e6) & (v > 5.0)
    assert left.sum() > 50 and right.sum() > 50 and braking.sum() > 20
    assert np.median(r[left]) > 0.005 and np.median(r[right]) < -0.005
    assert np.median(p[braking]) > 0.003


def test_curves_are_banked_inwards():
    from driftless_lab.sim import route, scenarios

    b = route.RouteBuilder(a_lat_max=4.0)
    rng = np.random.default_rng(2)
    scenarios.highway(b, rng, 1.0)
    scenarios.garage(b, rng, 1.0)
    r = b.build()
    banked = (np.abs(r.bank) > 0.005) & (np.abs(r.kappa) > 1e-4)
    assert banked.sum() > 100
    inwards = np.sign(r.bank[banked]) == -np.sign(r.kappa[banked])
    assert inwards.mean() > 0.995  # all but the 10 m bank transitions next to a curve the other way


def test_correvit_measures_the_cog_velocity(test_track_drive):
    settings, drive, _ = test_track_drive
    cv, truth = drive.tables["correvit"], drive.tables["truth"]
    assert cv[0, 0] > settings["standstill_s"] - 1.0  # no rows while the car stands
    vx = np.interp(cv[:, 0], truth[:, 0], truth[:, 11])
    vy = np.interp(cv[:, 0], truth[:, 0], truth[:, 12])
    speed = np.hypot(vx, vy)
    # 0.1 % speed and 0.1 deg angle error (per drive), and noise
    assert np.sqrt(np.mean((cv[:, 1] - vx) ** 2)) < 0.003 * speed.max() + 0.01
    assert np.sqrt(np.mean((cv[:, 2] - vy) ** 2)) < 0.004 * speed.max() + 0.01


def test_speedometer_reads_high(test_track_drive):
    settings, drive, _ = test_track_drive
    osd = drive.tables["osd"]
    truth = drive.tables["truth"]
    v = np.interp(osd[:, 0], truth[:, 0], truth[:, 11])
    steady = v > 8.0
    ratio = np.median(osd[steady, 1] / v[steady])
    assert 1.0 < ratio < 1.1
    # it is driven by the front wheel-speed sensors: it reads high against them by its own gain
    front = 0.5 * (osd[steady, 6] + osd[steady, 7])
    assert np.median(osd[steady, 1] / front) == pytest.approx(1 + settings["speedometer_gain"], abs=0.005)


def test_noise_free_imu_integrates_to_truth(car):
    """The IMU synthesis (lever arm, mounting, Earth rate, Coriolis) is consistent with the truth:
    with every error switched off, strapdown dead reckoning stays within decimetres."""
    zero = imu.AxisNoise(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    quiet = dataclasses.replace(imu.NAVIGATION, accel=zero, gyro=zero)
    saved = imu.PRESETS["navigation"]
    imu.PRESETS["navigation"] = quiet
    try:
        settings = simulate.drive_settings(11, 1, 3.0, "navigation")
        drive, diag = simulate.simulate_drive(settings, car, "quiet")
    finally:
        imu.PRESETS["navigation"] = saved
    sigma = dict(realism.INIT_SIGMA)
    try:
        for k in realism.INIT_SIGMA:
            realism.INIT_SIGMA[k] = 0.0
        err = realism.dead_reckon(drive, settings["standstill_s"] - 10.0, 90.0, np.random.default_rng(0),
                                  diag["extra"]["imu_bias"])
    finally:
        realism.INIT_SIGMA.update(sigma)
    assert err.max() < 0.3


def test_gnss_absent_in_the_garage(garage_drive):
    _, drive, _ = garage_drive
    gnss = drive.tables["gnss"]
    gaps = np.diff(gnss[:, 0])
    assert gaps.max() > 20.0  # the garage: no sky for tens of seconds
    assert np.median(gaps) < 0.11  # 10 Hz elsewhere
    # ramps and spirals: the garage climbs and comes back down
    z = drive.tables["truth"][:, 3]
    assert z.max() - z.min() > 4.0


def test_data_set_bytes_do_not_depend_on_the_worker_pool(tmp_path):
    one = simulate.simulate_dataset(tmp_path / "one", hours=0.0, seed=5, drive_minutes=1.0, jobs=1,
                                    progress=False, n_drives=2)
    two = simulate.simulate_dataset(tmp_path / "two", hours=0.0, seed=5, drive_minutes=1.0, jobs=2,
                                    progress=False, n_drives=2)
    assert one["drives"] == two["drives"] == 2
    files = sorted(p.relative_to(tmp_path / "one") for p in (tmp_path / "one").rglob("*") if p.is_file())
    assert any(f.name == "imu_bias.csv" for f in files)
    for f in files:
        assert (tmp_path / "one" / f).read_bytes() == (tmp_path / "two" / f).read_bytes(), f


def test_same_seed_same_bytes(car, tmp_path):
    settings = simulate.drive_settings(11, 2, 1.0, "mems")
    for out in ("a", "b"):
        drive, _ = simulate.simulate_drive(settings, car, "same")
        write_drive(tmp_path / out, drive)
    for f in sorted((tmp_path / "a").iterdir()):
        assert f.read_bytes() == (tmp_path / "b" / f.name).read_bytes(), f.name
    other = simulate.drive_settings(12, 2, 1.0, "mems")
    assert other["noise_seed"] != settings["noise_seed"]


def test_split_is_70_10_20():
    for n in (10, 20, 30):
        splits = [simulate.split_of(i) for i in range(n)]
        assert splits.count("train") == 7 * n // 10
        assert splits.count("validation") == n // 10
        assert splits.count("test") == 2 * n // 10


def test_cli_writes_a_dataset(tmp_path):
    from driftless_lab.__main__ import main

    assert main(["simulate", "--out", str(tmp_path), "--drives", "2", "--drive-minutes", "1", "--seed", "4",
                 "--quiet", "--jobs", "1"]) == 0
    split = (tmp_path / "split.json").read_text()
    assert "sim-s4-000" in split and "sim-s4-001" in split
    for name in ("sim-s4-000", "sim-s4-001"):
        read_drive(tmp_path / name)
    report = tmp_path / "realism.json"
    assert main(["realism", "--data", str(tmp_path), "--split", "train", "--quiet", "--json", str(report)]) == 0
    r = json.loads(report.read_text())
    assert r["drives"] == 2
    assert math.isfinite(r["wheel_speed_baseline"]["vx"]["mae"])
    assert r["dead_reckoning_max_horizontal_error_m"]["600"]["n"] == 0  # 1-minute drives hold no window
    assert main(["validate", str(tmp_path / "sim-s4-000")]) == 0
    (tmp_path / "sim-s4-001" / "osd.csv").write_text("t,speedometer\n0,1\n")
    assert main(["validate", str(tmp_path / "sim-s4-001")]) == 1


def test_wheel_speed_baseline_error_is_of_the_real_order(test_track_drive):
    """The simple wheel-speed baseline errs by decimetres per second, as on the real car (Table I)."""
    _, drive, _ = test_track_drive
    b = realism.baseline_velocity(drive)
    mae_x = np.mean(np.abs(b["ex"]))
    mae_y = np.mean(np.abs(b["ey"]))
    assert 0.02 < mae_x < 0.5
    assert 0.005 < mae_y < 0.3


def test_white_only_gnss_reports_its_true_sigma(test_track_drive):
    from driftless_lab.sim import sensors

    _, drive, _ = test_track_drive
    truth = drive.tables["truth"]
    t = truth[:, 0]
    # a minimal kinematics record: position and attitude, no lever arm
    from scipy.spatial.transform import Rotation

    k = {"t": t, "pos": truth[:, 1:4], "att": Rotation.from_quat(truth[:, [5, 6, 7, 4]])}
    mounts = sensors.Mounts(np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3))
    fixes = sensors.gnss_samples(k, mounts, np.ones(len(t), bool), np.random.default_rng(0), 10, white_only=True)
    err = fixes[:, 1:4] - truth[::10, 1:4]
    np.testing.assert_allclose(err.std(axis=0) / fixes[0, 4:7], 1.0, atol=0.1)
    assert np.abs(err.mean(axis=0)).max() < 3 * fixes[0, 6] / np.sqrt(len(err))


def test_a_fleet_has_every_make_variants_and_vehicles_set_aside(tmp_path):
    """`simulate --fleet`: the three makes, variants within their ranges, each vehicle's profile
    in every drive of it, and test_unseen: a whole make and a variant of each other make,
    none of whose drives is in train, validation or test."""
    vehicles = simulate.fleet_setup(7, 6)
    assert {v["make"] for v in vehicles} == set(simulate.FLEET_MAKES)
    assert sum(v["variant"] is None for v in vehicles) == len(simulate.FLEET_MAKES)
    for v in vehicles:
        if v["variant"] is not None:
            c = v["variant"]
            assert 0.9 <= c["mass_scale"] <= 1.1 and 0.9 <= c["wheelbase_scale"] <= 1.1
            assert 0.9 <= c["track_scale"] <= 1.1 and 13.0 <= v["steering_ratio"] <= 18.0
        p = v["profile"]
        assert 0.010 <= p["can_latency_s"] + sensors.LATENCY["wheel_speed"] <= 0.040
        assert 0.01 <= p["speedometer_gain"] <= 0.05 and abs(p["yaw_rate_bias_rad_s"]) <= 0.5 * math.pi / 180
    unseen = {v["vehicle_id"] for v in vehicles if v["unseen"]}
    makes_unseen = [v["make"] for v in vehicles if v["unseen"]]
    assert all(v["unseen"] for v in vehicles if v["make"] == simulate.UNSEEN_MAKE)
    for make in simulate.FLEET_MAKES:
        assert make in makes_unseen, make
        assert any(v["make"] == make and not v["unseen"] for v in vehicles) or make == simulate.UNSEEN_MAKE
    with pytest.raises(ValueError):
        simulate.fleet_setup(7, 5)
    # about a third of the drives begin in motion, the vehicle's profile in each
    drives = [simulate.fleet_drive_settings(simulate.drive_settings(7, i, 12.0, "navigation"), vehicles[i % 6])
              for i in range(200)]
    share = sum(d["start_in_motion_s"] is not None for d in drives) / len(drives)
    assert abs(share - simulate.IN_MOTION_SHARE) < 0.1, share
    assert all(d["yaw_rate_bias_rad_s"] == vehicles[i % 6]["profile"]["yaw_rate_bias_rad_s"]
               for i, d in enumerate(drives))

    summary = simulate.simulate_dataset(tmp_path, hours=0.0, seed=7, drive_minutes=1.0, jobs=1,
                                        progress=False, n_drives=6, fleet=6)
    split = json.loads((tmp_path / "split.json").read_text())
    assert summary["drives"] == 6
    assert sorted(split["test_unseen"]) == sorted(
        f"sim-s7-{i:03d}" for i, v in enumerate(vehicles) if v["unseen"])
    for name in split["train"] + split["validation"] + split["test"]:
        assert read_drive(tmp_path / name).meta["vehicle"]["id"] not in unseen
    variant = next(i for i, v in enumerate(vehicles) if v["variant"] is not None)
    d = read_drive(tmp_path / f"sim-s7-{variant:03d}")
    v = vehicles[variant]
    base = veh_mod.passenger_car(v["make"]).raw
    assert d.meta["vehicle"]["model"] == v["make"] and d.meta["vehicle"]["id"] == v["vehicle_id"]
    assert d.meta["vehicle"]["wheelbase_m"] == pytest.approx((base.a + base.b) * v["variant"]["wheelbase_scale"])
    assert d.meta["vehicle"]["steering_ratio"] == v["steering_ratio"]
    assert d.meta["imu_grade"] == v["imu_grade"]
    # the vehicle's yaw-rate resolution
    step = v["profile"]["yaw_rate_step_rad_s"]
    yaw = d.tables["osd"][:, 1 + list(OSD_CHANNELS).index("yaw_rate")]
    assert np.allclose(yaw / step, np.round(yaw / step), atol=1e-6)
