"""Pose cells: attractor behaviour (NumPy reference and Taichi), and Taichi == NumPy step by step."""

import functools
import json
import os
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from brainslam_ti.slam import _taichi
from brainslam_ti.slam.config import RatSLAMConfig
from brainslam_ti.slam.posecells import NumpyPoseCells, TaichiPoseCells, circular_distance, make_pose_cells

BACKENDS = [NumpyPoseCells, TaichiPoseCells]
CFG = RatSLAMConfig()
SHAPE = np.array([CFG.nx, CFG.ny, CFG.ntheta])
# OpenRatSLAM's injection energy of a view cell seen for the first time (decay = 1)
FIRST_ENERGY = CFG.inject_energy * (30.0 - np.exp(1.2)) / 30.0


def settled(cls, start, steps=60, config=CFG):
    pc = cls(config, start=start)
    for _ in range(steps):
        pc.step(0.0, 0.0)
    return pc


def travel(pc, vtrans, vrot, steps):
    """Unwrapped displacement (3,) cells of the centre over `steps` steps."""
    shape = np.array(pc.shape)
    total = np.zeros(3)
    previous = pc.centre.copy()
    for _ in range(steps):
        centre = pc.step(vtrans, vrot)
        total += circular_distance(centre, previous, shape)
        previous = centre.copy()
    return total


def heading_error_deg(moved, layer):
    """Angle (deg) between the x/y displacement and layer `layer`'s heading."""
    heading = layer * 2 * np.pi / CFG.ntheta
    return abs(np.degrees(np.angle(np.exp(1j * (np.arctan2(moved[1], moved[0]) - heading)))))


@pytest.mark.parametrize("cls", BACKENDS)
@pytest.mark.parametrize("start", [(4, 17, 30), (4.3, 16.8, 29.6)])
def test_lone_bump_stays_put_and_keeps_unit_sum(cls, start):
    pc = settled(cls, start=start)
    np.testing.assert_allclose(pc.centre, start, atol=1e-9)  # a continuous start is kept exactly
    for _ in range(150):
        pc.step(0.0, 0.0)
        assert pc.activity().sum() == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(pc.centre, start, atol=1e-9)
    assert pc.n_reseeds == 0


@pytest.mark.parametrize("cls", BACKENDS)
@pytest.mark.parametrize("v", [0.05, 0.1, 0.25, 0.5, 1.0, 1.7])
@pytest.mark.parametrize("layer", [0, 2, 4, 9, 22])
def test_translation_moves_n_times_v_across_the_wrap(cls, layer, v):
    """n steps of v cells along layer `layer`'s heading move the centre by n * v (12 cells) within 2 %,
    in that direction, at rat speeds (0.05-0.25 cell/step) as well as at more than a cell per step, on
    axis and diagonal layers. The bump starts 8 cells from the grid middle along its heading, off-cell,
    so the move crosses the wrap."""
    heading = np.array([np.cos(layer * 2 * np.pi / CFG.ntheta), np.sin(layer * 2 * np.pi / CFG.ntheta)])
    start = np.array([10.4, 10.4]) + 8 * heading
    pc = settled(cls, start=(*start, layer))
    n = int(np.ceil(12 / v))
    moved = travel(pc, v, 0.0, n)
    expected = n * v * heading
    assert np.hypot(*moved[:2]) == pytest.approx(n * v, rel=0.02)
    assert np.hypot(*(moved[:2] - expected)) < 0.02 * n * v  # also bounds the heading error (< 1.2 deg)
    assert heading_error_deg(moved, layer) < 0.5
    assert abs(moved[2]) < 0.05
    end = start + moved[:2]
    assert np.any((end < 0) | (end >= SHAPE[:2]))
    np.testing.assert_allclose(circular_distance(pc.centre[:2], end, SHAPE[:2]), 0.0, atol=1e-9)


@pytest.mark.parametrize("cls", BACKENDS)
@pytest.mark.parametrize("rate", [0.05, 0.25, 0.5])
def test_pure_rotation_moves_theta_only(cls, rate):
    """Rotation by `rate` theta cells per step is a shift of the grid frame: exact, at any rate."""
    pc = settled(cls, start=(6, 12, 30))
    dtheta = 2 * np.pi / CFG.ntheta
    n = int(round(10 / rate))
    moved = travel(pc, 0.0, rate * dtheta, n)
    assert moved[2] == pytest.approx(10.0, abs=1e-9)
    np.testing.assert_allclose(pc.centre, [6, 12, 4], atol=1e-9)
    back = travel(pc, 0.0, -rate * dtheta, n)
    assert back[2] == pytest.approx(-10.0, abs=1e-9)
    np.testing.assert_allclose(pc.centre, [6, 12, 30], atol=1e-9)


@pytest.mark.parametrize("cls", BACKENDS)
def test_turning_path_follows_the_dead_reckoning(cls):
    """Moving 0.15 cell/step while turning 0.02 rad/step (two thirds of a circle) ends where the same
    odometry dead-reckons (rotate, then move along the new heading): within 2 % of the 60-cell path."""
    v, turn, n = 0.15, 0.02, 400
    pc = settled(cls, start=(10, 10, 3))
    moved = travel(pc, v, turn, n)
    headings = 3 * 2 * np.pi / CFG.ntheta + turn * np.arange(1, n + 1)
    reckoned = v * np.array([np.cos(headings).sum(), np.sin(headings).sum()])
    assert np.hypot(*(moved[:2] - reckoned)) < 0.02 * n * v
    assert moved[2] == pytest.approx(n * turn / (2 * np.pi / CFG.ntheta), abs=0.05)


@pytest.mark.parametrize("cls", BACKENDS)
def test_injection_lands_at_the_continuous_pose(cls):
    """After sub-cell moves the grid frame is off-cell; `cell_of` picks the grid cell standing nearest to
    a continuous pose, so a bump built by injections there sits at that pose (within half a cell per
    axis, exactly where the cell stands)."""
    pc = settled(cls, start=(5, 5, 0))
    travel(pc, 0.1, 0.0, 33)  # 3.3 cells along +x
    travel(pc, 0.0, 0.35 * 2 * np.pi / CFG.ntheta, 2)  # 0.7 theta cells
    target = np.array([15.0, 14.0, 28.0])
    cell = pc.cell_of(target)
    stands_at = np.array(cell) + pc.offset
    assert np.all(np.abs(circular_distance(stands_at, target, SHAPE)) <= 0.5)
    assert np.abs(circular_distance(stands_at, target, SHAPE)).max() > 0.2  # off-cell: a real test
    for _ in range(5):
        pc.step(0.0, 0.0, cell, FIRST_ENERGY)
    for _ in range(200):
        pc.step(0.0, 0.0)
    np.testing.assert_allclose(circular_distance(pc.centre, stands_at, SHAPE), 0.0, atol=0.05)


@pytest.mark.parametrize("cls", BACKENDS)
def test_competing_bump_needs_more_than_one_injection(cls):
    far = (15, 14, 28)
    once = settled(cls, start=(5, 5, 10))
    once.step(0.0, 0.0, far, FIRST_ENERGY)
    for _ in range(200):
        once.step(0.0, 0.0)
    np.testing.assert_allclose(once.centre, [5, 5, 10], atol=0.05)

    repeated = settled(cls, start=(5, 5, 10))
    for _ in range(5):
        repeated.step(0.0, 0.0, far, FIRST_ENERGY)
    for _ in range(200):
        repeated.step(0.0, 0.0)
    np.testing.assert_allclose(repeated.centre, far, atol=0.05)


@pytest.mark.parametrize("cls", BACKENDS)
def test_all_dead_network_is_reseeded_at_the_last_centre(cls):
    config = replace(CFG, global_inhibition=1.0)  # more than any cell can hold: everything dies each step
    pc = cls(config, start=(7, 8, 9))
    for step in range(1, 6):
        centre = pc.step(0.0, 0.0)
        assert pc.n_reseeds == step
        np.testing.assert_allclose(centre, [7, 8, 9], atol=1e-12)
        assert pc.activity().sum() == pytest.approx(1.0)
    # the re-seeded unit is still path-integrated in the same step (layer 9 heads along +y)
    centre = pc.step(0.25, 0.0)
    np.testing.assert_allclose(centre, [7, 8.25, 9], atol=0.01)


def test_bad_input_raises():
    pc = NumpyPoseCells(CFG)
    with pytest.raises(ValueError, match="non-finite"):
        pc.step(float("nan"), 0.0)
    with pytest.raises(ValueError, match="start"):
        NumpyPoseCells(CFG, start=(1.0, 2.0, float("nan")))


def random_drive(seed, steps, shape):
    """Odometry and injections that exercise everything: reversing, >1 cell moves, wraps, far bumps."""
    rng = np.random.default_rng(seed)
    vtrans = rng.uniform(-0.6, 1.6, steps)
    vrot = rng.normal(0.0, 0.4, steps)
    far = rng.random(steps) < 0.04
    near = (~far) & (rng.random(steps) < 0.25)
    cells = rng.integers(0, shape, (steps, 3))
    offsets = rng.integers(-3, 4, (steps, 3))
    energy = rng.uniform(0.01, 0.15, steps)
    return vtrans, vrot, far, near, cells, offsets, energy


def drive(pc, seed, steps):
    """Run `random_drive`; near injections are placed relative to the current centre."""
    vtrans, vrot, far, near, cells, offsets, energy = random_drive(seed, steps, pc.shape)
    for i in range(steps):
        inject = None
        if far[i]:
            inject = tuple(cells[i])
        elif near[i]:
            inject = tuple(np.add(pc.cell_of(pc.centre), offsets[i]))
        yield pc.step(vtrans[i], vrot[i], inject, energy[i])


@pytest.mark.parametrize("shape,steps,kernels", [((21, 21, 36), 1200, (7, 5)), ((23, 17, 30), 500, (7, 5)),
                                                 ((21, 21, 36), 300, (5, 7))])
def test_taichi_matches_numpy_step_by_step(shape, steps, kernels):
    """Also with other kernel sizes: they are compile-time arguments of the Taichi kernel."""
    config = replace(CFG, nx=shape[0], ny=shape[1], ntheta=shape[2], exc_size=kernels[0], inh_size=kernels[1])
    ref = NumpyPoseCells(config, start=(3, 5, 7))
    fast = TaichiPoseCells(config, start=(3, 5, 7))
    for i, (a, b) in enumerate(zip(drive(ref, 1, steps), drive(fast, 1, steps))):
        np.testing.assert_allclose(circular_distance(b, a, np.array(shape)), 0.0, atol=1e-9, err_msg=f"step {i}")
        np.testing.assert_allclose(fast.activity(), ref.P, rtol=0, atol=1e-12, err_msg=f"step {i}")
    assert fast.n_reseeds == ref.n_reseeds


def test_taichi_active_region_stays_small():
    """A moving bump keeps a few hundred cells and a box of a few cells per axis, whatever the grid."""
    for n in (21, 61):
        pc = TaichiPoseCells(replace(CFG, nx=n, ny=n), start=(n // 2, n // 2, 5))
        travel(pc, 0.3, 0.02, 200)
        assert 50 < pc.n_active < 400
        assert np.all(pc.box[:, 1] <= 10)


RUN_IN_SUBPROCESS = """
import json, sys
import numpy as np
sys.path.insert(0, {test_dir!r})
from test_posecells import CFG, drive
from brainslam_ti.slam.posecells import TaichiPoseCells
pc = TaichiPoseCells(CFG, start=(3, 5, 7))
centres = np.array(list(drive(pc, 2, {steps})))
print(json.dumps({{"centres": centres.tolist(), "activity": pc.activity().ravel().tolist()}}))
"""


def run_taichi_subprocess(steps, **env):
    code = RUN_IN_SUBPROCESS.format(test_dir=os.path.dirname(os.path.abspath(__file__)), steps=steps)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         env={**os.environ, **env})
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout.strip().splitlines()[-1])
    return np.array(result["centres"]), np.array(result["activity"])


def test_taichi_identical_with_one_and_two_threads():
    c1, p1 = run_taichi_subprocess(300, TI_CPU_MAX_NUM_THREADS="1")
    c2, p2 = run_taichi_subprocess(300, TI_CPU_MAX_NUM_THREADS="2")
    assert np.array_equal(c1, c2)
    assert np.array_equal(p1, p2)


def test_fast_launcher_equals_the_plain_kernel_call():
    """`_taichi.launcher` reuses one launch context; it must run the same kernel on the same array."""
    pcs = [TaichiPoseCells(CFG, start=(3, 5, 7)) for _ in range(2)]
    assert not isinstance(pcs[0]._launch, functools.partial)  # the fast path is active on this Taichi
    pcs[1]._launch = functools.partial(_taichi.run_step, pcs[1]._S)
    for a, b in zip(drive(pcs[0], 3, 300), drive(pcs[1], 3, 300)):
        assert np.array_equal(a, b)
    assert np.array_equal(pcs[0]._S, pcs[1]._S)


def test_taichi_in_debug_mode_has_no_out_of_bounds_access():
    """TI_DEBUG=1 turns on Taichi's bounds checks, which would raise on any out-of-range index."""
    centres, activity = run_taichi_subprocess(150, TI_DEBUG="1")
    ref = NumpyPoseCells(CFG, start=(3, 5, 7))
    expected = np.array(list(drive(ref, 2, 150)))
    np.testing.assert_allclose(circular_distance(centres, expected, SHAPE), 0.0, atol=1e-9)
    np.testing.assert_allclose(activity, ref.P.ravel(), atol=1e-12)


def test_backend_selection():
    assert isinstance(make_pose_cells(replace(CFG, backend="numpy")), NumpyPoseCells)
    assert isinstance(make_pose_cells(CFG), TaichiPoseCells)
