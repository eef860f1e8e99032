"""Tests of pica_ti.body.motion (procedural motions, .npz I/O, resampling). No Anny needed."""

import math
import os

import numpy as np
import pytest

from pica_ti.errors import MotionError
from pica_ti.body.motion import (
    ANNY_BONE_NAMES, GRAVITY, MOTION_NAMES, ROTATION_LIMIT, Motion, make_motion,
    matrix_to_rotvec, motion_params, rotvec_to_matrix,
)

# The Anny rig's bones, copied here so the tests do not depend on the module's default.
BONES = [
    'root', 'pelvis.L', 'upperleg01.L', 'upperleg02.L', 'lowerleg01.L', 'lowerleg02.L', 'foot.L',
    'toe1-1.L', 'toe1-2.L', 'toe2-1.L', 'toe2-2.L', 'toe2-3.L', 'toe3-1.L', 'toe3-2.L', 'toe3-3.L',
    'toe4-1.L', 'toe4-2.L', 'toe4-3.L', 'toe5-1.L', 'toe5-2.L', 'toe5-3.L', 'pelvis.R',
    'upperleg01.R', 'upperleg02.R', 'lowerleg01.R', 'lowerleg02.R', 'foot.R', 'toe1-1.R',
    'toe1-2.R', 'toe2-1.R', 'toe2-2.R', 'toe2-3.R', 'toe3-1.R', 'toe3-2.R', 'toe3-3.R',
    'toe4-1.R', 'toe4-2.R', 'toe4-3.R', 'toe5-1.R', 'toe5-2.R', 'toe5-3.R', 'spine05', 'spine04',
    'spine03', 'spine02', 'spine01', 'clavicle.L', 'shoulder01.L', 'upperarm01.L',
    'upperarm02.L', 'lowerarm01.L', 'lowerarm02.L', 'wrist.L', 'finger1-1.L', 'finger1-2.L',
    'finger1-3.L', 'metacarpal1.L', 'finger2-1.L', 'finger2-2.L', 'finger2-3.L',
    'metacarpal2.L', 'finger3-1.L', 'finger3-2.L', 'finger3-3.L', 'metacarpal3.L',
    'finger4-1.L', 'finger4-2.L', 'finger4-3.L', 'metacarpal4.L', 'finger5-1.L', 'finger5-2.L',
    'finger5-3.L', 'clavicle.R', 'shoulder01.R', 'upperarm01.R', 'upperarm02.R',
    'lowerarm01.R', 'lowerarm02.R', 'wrist.R', 'finger1-1.R', 'finger1-2.R', 'finger1-3.R',
    'metacarpal1.R', 'finger2-1.R', 'finger2-2.R', 'finger2-3.R', 'metacarpal2.R',
    'finger3-1.R', 'finger3-2.R', 'finger3-3.R', 'metacarpal3.R', 'finger4-1.R', 'finger4-2.R',
    'finger4-3.R', 'metacarpal4.R', 'finger5-1.R', 'finger5-2.R', 'finger5-3.R', 'neck01',
    'neck02', 'neck03', 'head', 'eye.L', 'eye.R',
]
B = {b: i for i, b in enumerate(BONES)}

# motion-specific arguments used for the hard-case-like settings
EXTRA = {"spin": {"rate": 3.0}, "jump": {"peak_accel_g": 3.0}}


def gen(name, frames, fps=30.0, **kw):
    args = dict(EXTRA.get(name, {}))
    args.update(kw)
    return make_motion(name, frames, fps=fps, bone_names=BONES, **args)


# ---------------------------------------------------------------------------- helpers

def angular_steps(m):
    """Per-frame rotation increments (T-1, J, 3) [rad/frame], from R_t^T R_{t+1} (no wrap)."""
    r = rotvec_to_matrix(m.rotvec.astype(np.float64))
    return matrix_to_rotvec(np.swapaxes(r[:-1], -1, -2) @ r[1:])


def jump_ratio(v):
    """max_t |v_{t+1} - v_t| / median_t |v_t| over frames that move; v is (N, D) per-frame change.

    For a C1 signal sampled at fps F this is ~ (omega / F); a velocity discontinuity makes it
    O(1) whatever the rate. Returns None when nothing moves.
    """
    v = v.reshape(len(v), -1)
    speed = np.linalg.norm(v, axis=1)
    moving = speed[speed > 1e-9]
    if len(moving) == 0:
        return None
    return float(np.linalg.norm(np.diff(v, axis=0), axis=1).max() / np.median(moving))


def continuity_ratios(m):
    rot = jump_ratio(angular_steps(m))
    tr = jump_ratio(np.diff(m.root_translation.astype(np.float64), axis=0))
    return rot, tr


# ---------------------------------------------------------------------------- rotations

def test_rotvec_matrix_round_trip_including_near_pi():
    rng = np.random.default_rng(0)
    axes = rng.normal(size=(500, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([rng.uniform(0, math.pi - 1e-3, 400), np.full(50, 0.0),
                             math.pi - rng.uniform(0, 1e-7, 50)])
    rv = axes * angles[:, None]
    r = rotvec_to_matrix(rv)
    np.testing.assert_allclose(r @ np.swapaxes(r, 1, 2), np.broadcast_to(np.eye(3), r.shape),
                               atol=1e-12)
    back = matrix_to_rotvec(r)
    # same rotation (near pi, -axis*pi is the same rotation, so compare matrices too)
    np.testing.assert_allclose(rotvec_to_matrix(back), r, atol=1e-9)
    np.testing.assert_allclose(back[:400], rv[:400], atol=1e-9)
    # +x rotation by a maps +y to (0, cos a, sin a)
    a = 0.3
    np.testing.assert_allclose(rotvec_to_matrix(np.array([a, 0, 0])) @ [0, 1, 0],
                               [0, math.cos(a), math.sin(a)], atol=1e-12)


# ---------------------------------------------------------------------------- every motion

@pytest.mark.parametrize("name", MOTION_NAMES)
def test_motion_starts_at_rest_is_finite_and_within_limits(name):
    fps = 60.0
    m = gen(name, 240, fps=fps)
    assert m.rotvec.shape == (240, len(BONES), 3) and m.rotvec.dtype == np.float32
    assert m.root_translation.shape == (240, 3) and m.root_translation.dtype == np.float32
    assert m.bone_names == BONES and m.fps == fps and m.name == name
    assert m.frames == 240 and m.duration == pytest.approx(239 / fps)
    assert np.all(m.rotvec[0] == 0.0) and np.all(m.root_translation[0] == 0.0)
    assert np.isfinite(m.rotvec).all() and np.isfinite(m.root_translation).all()
    ang = np.linalg.norm(m.rotvec.astype(np.float64), axis=-1)
    assert ang[:, 1:].max() <= ROTATION_LIMIT + 1e-6
    assert ang[:, 0].max() <= math.pi + 1e-6           # root (spin) is wrapped to [-pi, pi]
    # zero initial velocity: the first step is tiny next to the typical per-frame change
    for steps in (np.linalg.norm(angular_steps(m).reshape(239, -1), axis=1),
                  np.linalg.norm(np.diff(m.root_translation.astype(np.float64), axis=0), axis=1)):
        moving = steps[steps > 1e-9]
        if name == "rest":
            assert len(moving) == 0
            continue
        if len(moving):
            assert steps[0] <= 0.02 * np.median(moving), (steps[0], np.median(moving))
    if name != "rest":
        assert np.abs(m.rotvec).max() > 0.1              # it does move


@pytest.mark.parametrize("name", [n for n in MOTION_NAMES if n != "rest"])
def test_motion_velocity_is_continuous(name):
    # several periods (spin: 12 revolutions) at 120 fps
    m = gen(name, 4 * 120, fps=120.0)
    rot, tr = continuity_ratios(m)
    assert rot is not None and rot < 0.5, rot
    if tr is not None:
        assert tr < 0.5, tr


def test_continuity_check_detects_a_velocity_kink():
    """The continuity metric above does flag a C0-only motion (a bouncing |sin|)."""
    fps, n = 120.0, 480
    t = np.arange(n) / fps
    tr = np.zeros((n, 3), np.float32)
    tr[:, 1] = 0.2 * np.abs(np.sin(2 * math.pi * t))
    rv = np.zeros((n, len(BONES), 3), np.float32)
    rv[:, B["lowerleg01.L"], 0] = 0.5 * np.abs(np.sin(2 * math.pi * t))
    rot, trr = continuity_ratios(Motion(BONES, rv, tr, fps))
    assert rot > 1.0 and trr > 1.0


@pytest.mark.parametrize("name,params,period", [
    ("walk", {"steps_per_second": 2.0}, 1.0),
    ("run", {"steps_per_second": 3.0}, 2.0 / 3.0),
    ("arm_swing", {"frequency": 1.0}, 1.0),
    ("squat", {"period": 2.0}, 2.0),
    ("jump", {"peak_accel_g": None, "period": 0.75}, 0.75),
])
def test_periodic_motion_loops(name, params, period):
    """After the ramp, pose(t + P) == pose(t) and the velocity is continuous across the loop."""
    fps = 120.0
    m = gen(name, int(5 * period * fps) + 1, fps=fps, **params)
    p = int(round(period * fps))
    start = int(1.0 * fps)                            # past the ramp / jump preparation
    a, b = slice(start, m.frames - p), slice(start + p, m.frames)
    np.testing.assert_allclose(m.rotvec[b], m.rotvec[a], atol=2e-5)
    np.testing.assert_allclose(m.root_translation[b, :2], m.root_translation[a, :2], atol=2e-5)
    dz = m.root_translation[b, 2].astype(np.float64) - m.root_translation[a, 2]
    fwd = motion_params(name).get("forward_speed", (0.0,))[0]
    np.testing.assert_allclose(dz, fwd * period, atol=2e-5)
    rot, tr = continuity_ratios(m)
    assert rot < 0.5 and (tr is None or tr < 0.5)


def test_spin_is_continuous_over_many_revolutions_and_hits_rate():
    fps, rate = 60.0, 3.0
    m = gen("spin", int(5 * fps), fps=fps, rate=rate)
    # whole-body spin about +y only
    assert np.abs(m.rotvec[:, B["root"], [0, 2]]).max() == 0.0
    steps = angular_steps(m)[:, B["root"]]              # (T-1, 3) rad/frame
    ramp = motion_params("spin")["ramp"][0]
    after = steps[int(math.ceil(ramp * fps)) + 1:]
    rps = after[:, 1] * fps / (2 * math.pi)
    assert np.all(np.abs(rps - rate) <= 0.01 * rate), (rps.min(), rps.max())
    # total angle via unwrap agrees with 12+ revolutions
    theta = np.unwrap(m.rotvec[:, B["root"], 1].astype(np.float64))
    assert theta[-1] / (2 * math.pi) > rate * (m.duration - ramp)
    rot, _ = continuity_ratios(m)
    assert rot < 0.5
    # angular speed ramps monotonically from 0 to the rate
    assert np.all(np.diff(steps[:, 1]) >= -1e-6)
    # arms lift outwards: +z for .L, -z for .R
    assert m.rotvec[-1, B["upperarm01.L"], 2] > 0 > m.rotvec[-1, B["upperarm01.R"], 2]
    neg = gen("spin", 120, fps=fps, rate=-1.0)
    assert angular_steps(neg)[-1, B["root"], 1] < 0


def test_speed_scales_time_exactly():
    """speed=k at frame i is the speed-1 motion at frame k*i (ramp included), bit for bit.

    With s = frame / fps * speed, (i/30)*2 and (2i/30)*1 are the same float64 number.
    """
    for name in ("walk", "run", "arm_swing", "spin"):
        m2 = gen(name, 60, fps=30.0, speed=2.0)
        m1 = gen(name, 120, fps=30.0, speed=1.0)
        assert np.array_equal(m2.rotvec, m1.rotvec[::2]), name
        assert np.array_equal(m2.root_translation, m1.root_translation[::2]), name
    # a speed-2 walk has twice the cadence: its stride period is half as many frames
    walk = gen("walk", 200, fps=60.0, steps_per_second=2.0, speed=2.0)
    i = B["upperleg01.L"]
    np.testing.assert_allclose(walk.rotvec[120:170, i], walk.rotvec[150:200, i], atol=2e-6)


def test_walk_directions_and_in_place():
    m = gen("walk", 120, fps=30.0)
    tr = m.root_translation.astype(np.float64)
    assert tr[-1, 2] > 2.5                            # ~1 m/s along +z for 4 s
    v = np.diff(tr[:, 2]) * 30.0
    assert np.all(v >= -1e-6) and abs(v[-1] - 1.0) < 1e-3
    # left leg swings forward (negative x) while the left arm swings back (positive x)
    hip, arm = m.rotvec[:, B["upperleg01.L"], 0], m.rotvec[:, B["upperarm01.L"], 0]
    assert np.corrcoef(hip[30:], arm[30:])[0, 1] < -0.9
    assert m.rotvec[:, B["lowerleg01.L"], 0].min() >= 0.0     # knees only flex
    in_place = gen("walk", 120, forward_speed=0.0)
    assert np.all(in_place.root_translation[:, 2] == 0.0)


def test_run_is_bigger_than_walk_and_leans_forward():
    w, r = gen("walk", 180, fps=60.0), gen("run", 180, fps=60.0)
    for bone in ("upperleg01.L", "lowerleg01.L"):
        assert np.abs(r.rotvec[:, B[bone]]).max() > 1.3 * np.abs(w.rotvec[:, B[bone]]).max()
    assert r.rotvec[-1, B["spine05"], 0] > 0.1
    assert np.ptp(r.root_translation[60:, 1]) > np.ptp(w.root_translation[60:, 1])


@pytest.mark.parametrize("fps,speed", [(30.0, 1.0), (120.0, 1.0), (240.0, 0.8)])
def test_jump_peak_acceleration_matches_request(fps, speed):
    m = gen("jump", int(4 * fps), fps=fps, speed=speed, peak_accel_g=3.0)
    y = m.root_translation[:, 1].astype(np.float64)
    acc = np.diff(y, 2) * fps ** 2
    peak = np.abs(acc).max()
    assert abs(peak - 3 * GRAVITY) <= 0.1 * 3 * GRAVITY, peak / GRAVITY
    # flight is ballistic, apex at the requested height
    apex = int(np.argmax(y))
    assert acc[apex - 1] == pytest.approx(-GRAVITY * speed ** 2, rel=0.02)
    assert acc.min() >= -GRAVITY * max(speed ** 2, 1.0) * 1.02  # crouch lobe is -peak/3
    assert y.max() == pytest.approx(0.15, abs=0.01)
    # knees bend while the root is low, legs straight in flight
    knee = m.rotvec[:, B["lowerleg01.L"], 0]
    assert knee[np.argmin(y)] > 0.5 and knee[np.argmax(y)] < 1e-3


def test_jump_other_settings():
    m = gen("jump", 240, fps=120.0, peak_accel_g=None, height=0.3, period=1.0)
    assert m.root_translation[:, 1].max() == pytest.approx(0.3, abs=0.01)
    m6 = gen("jump", 240, fps=240.0, peak_accel_g=6.0)
    acc = np.diff(m6.root_translation[:, 1].astype(np.float64), 2) * 240.0 ** 2
    assert abs(np.abs(acc).max() - 6 * GRAVITY) <= 0.1 * 6 * GRAVITY
    with pytest.raises(MotionError, match="period"):
        make_motion("jump", 10, peak_accel_g=3.0, period=1.0)
    with pytest.raises(MotionError, match="period"):
        make_motion("jump", 10, period=0.2)            # shorter than the flight time
    with pytest.raises(MotionError, match="peak_accel_g"):
        make_motion("jump", 10, peak_accel_g=3.0, speed=2.0)


def test_squat_keeps_feet_roughly_planted():
    m = gen("squat", 200, fps=40.0)
    hip = -m.rotvec[:, B["upperleg01.L"], 0].astype(np.float64)
    knee = m.rotvec[:, B["lowerleg01.L"], 0].astype(np.float64)
    np.testing.assert_allclose(knee, 2 * hip, atol=1e-6)
    drop = -m.root_translation[:, 1].astype(np.float64)
    np.testing.assert_allclose(drop, 0.84 * (1 - np.cos(hip)), atol=1e-5)
    assert drop.max() == pytest.approx(0.25, abs=1e-3)


def test_arm_swing_goes_forward_and_inward():
    m = gen("arm_swing", 200, fps=40.0)
    lx, lz = m.rotvec[:, B["upperarm01.L"], 0], m.rotvec[:, B["upperarm01.L"], 2]
    rz = m.rotvec[:, B["upperarm01.R"], 2]
    assert lx.min() < -0.9 and lx.max() > 0.9            # large forward / back swing
    fwd = np.argmin(lx)
    assert lz[fwd] < -0.4 and rz[fwd] > 0.4              # adducted (across the front) when forward


def test_generators_look_bones_up_by_name():
    perm = np.random.default_rng(1).permutation(len(BONES))
    names = [BONES[i] for i in perm]
    ref = gen("walk", 40)
    m = make_motion("walk", 40, bone_names=names)
    np.testing.assert_array_equal(m.rotvec, ref.rotvec[:, perm])
    assert make_motion("walk", 5).bone_names == ANNY_BONE_NAMES == BONES
    rig = [b for b in BONES if b != "foot.L"]
    with pytest.raises(MotionError, match=r"foot\.L"):
        make_motion("walk", 5, bone_names=rig)
    make_motion("spin", 5, bone_names=rig)               # spin does not need the foot


# ---------------------------------------------------------------------------- make_motion errors

def test_make_motion_errors():
    with pytest.raises(MotionError, match="dance") as e:
        make_motion("dance", 10)
    assert "walk" in str(e.value) and "squat" in str(e.value)
    with pytest.raises(MotionError, match="frames"):
        make_motion("walk", 0)
    with pytest.raises(MotionError, match="frames"):
        make_motion("walk", 2.5)
    with pytest.raises(MotionError, match="fps"):
        make_motion("walk", 10, fps=-1)
    with pytest.raises(MotionError, match="speed"):
        make_motion("walk", 10, speed=0)
    with pytest.raises(MotionError, match="wobble"):
        make_motion("walk", 10, wobble=1.0)
    with pytest.raises(MotionError, match="hip_amplitude"):
        make_motion("walk", 10, hip_amplitude=5.0)
    with pytest.raises(MotionError, match="rate"):
        make_motion("spin", 10, rate=float("nan"))
    with pytest.raises(MotionError, match="forward_speed"):
        make_motion("walk", 10, forward_speed=-1.0)
    assert issubclass(MotionError, ValueError)


# ---------------------------------------------------------------------------- resampling

def test_resampled_matches_direct_generation():
    walk30 = gen("walk", 91, fps=30.0)
    up = walk30.resampled(60.0)
    assert up.frames == 181 and up.fps == 60.0 and up.duration == pytest.approx(walk30.duration)
    np.testing.assert_allclose(up.rotvec[::2], walk30.rotvec, atol=1e-6)
    direct = gen("walk", 181, fps=60.0)
    err = np.linalg.norm(matrix_to_rotvec(
        np.swapaxes(rotvec_to_matrix(up.rotvec.astype(np.float64)), -1, -2)
        @ rotvec_to_matrix(direct.rotvec.astype(np.float64))), axis=-1)
    assert err.max() < 5e-3
    np.testing.assert_allclose(up.root_translation, direct.root_translation, atol=1e-3)
    # spin at 3 rev/s: 36 degrees per frame at 30 fps, rotvec wraps around pi
    spin30 = gen("spin", 61, fps=30.0)
    spin90 = spin30.resampled(90.0)
    direct = gen("spin", 181, fps=90.0)
    ir = B["root"]
    rel = matrix_to_rotvec(np.swapaxes(rotvec_to_matrix(spin90.rotvec[:, ir].astype(np.float64)),
                                       -1, -2) @ rotvec_to_matrix(direct.rotvec[:, ir]))
    err = np.linalg.norm(rel, axis=-1)
    assert err[60:].max() < 1e-5 and err.max() < 0.05
    down = walk30.resampled(10.0)
    assert down.frames == 31
    np.testing.assert_allclose(down.rotvec, walk30.rotvec[::3], atol=1e-6)
    same = walk30.resampled(30.0)
    assert np.array_equal(same.rotvec, walk30.rotvec)
    one = Motion(BONES, np.zeros((1, len(BONES), 3)), np.zeros((1, 3)), 30.0)
    assert one.resampled(60.0).frames == 1
    with pytest.raises(MotionError, match="fps"):
        walk30.resampled(0.0)


def test_rotation_matrices_shape():
    m = gen("arm_swing", 12)
    r = m.rotation_matrices()
    assert r.shape == (12, len(BONES), 3, 3) and r.dtype == np.float32
    np.testing.assert_allclose(r[0], np.broadcast_to(np.eye(3), (len(BONES), 3, 3)))


# ---------------------------------------------------------------------------- save / load

def test_save_load_round_trip(tmp_path):
    m = gen("spin", 50, fps=25.0)
    path = tmp_path / "spin.npz"
    m.save(path)
    assert sorted(os.listdir(tmp_path)) == ["spin.npz"]       # no temp files left behind
    back = Motion.load(path, expected_bone_names=BONES)
    assert back.bone_names == m.bone_names and back.fps == m.fps and back.name == "spin"
    assert np.array_equal(back.rotvec, m.rotvec)
    assert np.array_equal(back.root_translation, m.root_translation)
    assert back.rotvec.dtype == np.float32
    with np.load(path, allow_pickle=False) as d:
        assert set(d.files) == {"bone_names", "rotvec", "root_translation", "fps", "name"}
    m2 = gen("walk", 10)
    m2.save(str(path))                                         # overwrite in place
    assert Motion.load(str(path)).name == "walk"


def _write(path, **fields):
    base = dict(bone_names=np.array(BONES), rotvec=np.zeros((4, len(BONES), 3), np.float32),
                root_translation=np.zeros((4, 3), np.float32), fps=np.array(30.0),
                name=np.array("x"))
    base.update(fields)
    with open(path, "wb") as f:
        np.savez(f, **{k: v for k, v in base.items() if v is not None})
    return path


def test_load_errors(tmp_path):
    missing = tmp_path / "nope.npz"
    with pytest.raises(MotionError, match="nope.npz"):
        Motion.load(missing)
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a zip")
    with pytest.raises(MotionError, match="garbage.npz"):
        Motion.load(garbage)

    p = _write(tmp_path / "nofps.npz", fps=None)
    with pytest.raises(MotionError, match="fps") as e:
        Motion.load(p)
    assert "nofps.npz" in str(e.value)

    p = _write(tmp_path / "shape.npz", rotvec=np.zeros((4, len(BONES), 4), np.float32))
    with pytest.raises(MotionError, match=r"rotvec.*\(T, J, 3\)"):
        Motion.load(p)
    p = _write(tmp_path / "shape2.npz", root_translation=np.zeros((5, 3), np.float32))
    with pytest.raises(MotionError, match="root_translation"):
        Motion.load(p)
    p = _write(tmp_path / "empty.npz", rotvec=np.zeros((0, len(BONES), 3), np.float32),
               root_translation=np.zeros((0, 3), np.float32))
    with pytest.raises(MotionError, match="T >= 1"):
        Motion.load(p)

    rv = np.zeros((4, len(BONES), 3), np.float32)
    rv[2, 7, 1] = np.nan
    p = _write(tmp_path / "nan.npz", rotvec=rv)
    with pytest.raises(MotionError, match=r"non-finite.*\(2, 7, 1\)"):
        Motion.load(p)

    p = _write(tmp_path / "fps0.npz", fps=np.array(0.0))
    with pytest.raises(MotionError, match="fps"):
        Motion.load(p)

    p = _write(tmp_path / "jcount.npz", bone_names=np.array(BONES[:-1]))
    with pytest.raises(MotionError, match="bone_names"):
        Motion.load(p)

    # bone count mismatch against the body: both counts are named
    p = _write(tmp_path / "ok.npz")
    with pytest.raises(MotionError) as e:
        Motion.load(p, expected_bone_names=BONES[:-1])
    msg = str(e.value)
    assert "ok.npz" in msg and "104" in msg and "103" in msg and "index 103" in msg
    # bone name mismatch: the index and the names are given
    other = list(BONES)
    other[7] = "big_toe"
    with pytest.raises(MotionError) as e:
        Motion.load(p, expected_bone_names=other)
    msg = str(e.value)
    assert "index 7" in msg and "toe1-1.L" in msg and "big_toe" in msg
    assert Motion.load(p, expected_bone_names=BONES).frames == 4


def test_motion_constructor_validates():
    with pytest.raises(MotionError, match="rotvec"):
        Motion(BONES, np.zeros((3, len(BONES), 2)), np.zeros((3, 3)), 30.0)
    with pytest.raises(MotionError, match="root_translation"):
        Motion(BONES, np.zeros((3, len(BONES), 3)), np.zeros((3, 2)), 30.0)
    with pytest.raises(MotionError, match="fps"):
        Motion(BONES, np.zeros((3, len(BONES), 3)), np.zeros((3, 3)), -2.0)
    with pytest.raises(MotionError, match="duplicate"):
        Motion(BONES[:-1] + ["root"], np.zeros((3, len(BONES), 3)), np.zeros((3, 3)), 30.0)
    tr = np.zeros((3, 3))
    tr[1, 2] = np.inf
    with pytest.raises(MotionError, match=r"root_translation.*frame 1"):
        Motion(BONES, np.zeros((3, len(BONES), 3)), tr, 30.0)
