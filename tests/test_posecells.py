"""Pose cells: attractor behaviour (NumPy reference and Taichi), and Taichi == NumPy step by step."""

import json
import os
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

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
def test_lone_bump_stays_put_and_keeps_unit_sum(cls):
    pc = settled(cls, start=(4, 17, 30))
    start = pc.centre.copy()
    for _ in range(150):
        pc.step(0.0, 0.0)
        assert pc.activity().sum() == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(pc.centre, start, atol=1e-9)
    np.testing.assert_allclose(start, [4, 17, 30], atol=1e-9)
    assert pc.n_reseeds == 0


@pytest.mark.parametrize("cls", BACKENDS)
@pytest.mark.parametrize("layer,v", [(0, 0.5), (9, 0.5), (18, 0.5), (27, 0.5), (4, 1.0), (22, 1.0)])
def test_translation_moves_n_times_v_across_the_wrap(cls, layer, v):
    """60 steps of v = 0.5 or 1 cell move the bump 30-60 cells: more than the 21-cell axis (wraps).

    OpenRatSLAM's four-neighbour shift is within 2 % of n * v when each axis moves by about half a cell
    or more per step (see the slow-speed test below for what happens under that)."""
    pc = settled(cls, start=(10, 10, layer))
    n = 60
    moved = travel(pc, v, 0.0, n)
    assert np.hypot(*moved[:2]) == pytest.approx(n * v, rel=0.02)
    assert heading_error_deg(moved, layer) < 3.0
    assert abs(moved[2]) < 0.5  # layers around a diagonal move unequally, so theta may creep a little


@pytest.mark.parametrize("cls", BACKENDS)
@pytest.mark.parametrize("layer", [0, 4])
def test_moves_of_more_than_one_cell_per_step(cls, layer):
    pc = settled(cls, start=(3, 3, layer))
    v, n = 1.7, 25
    moved = travel(pc, v, 0.0, n)
    assert np.hypot(*moved[:2]) == pytest.approx(n * v, rel=0.02)
    assert heading_error_deg(moved, layer) < 3.0


@pytest.mark.parametrize("v,low", [(0.05, 0.80), (0.1, 0.84), (0.25, 0.89)])
def test_slow_translation_undershoots_but_keeps_its_heading(v, low):
    """A known property of OpenRatSLAM's dynamics, pinned here so a change shows: the four-neighbour
    shift blurs the bump towards its trailing cell and the next excite/inhibit re-sharpens it towards the
    old peak, so sub-cell steps cover only 80-95 % of the odometry (more loss for smaller steps and on
    diagonals). The experience map integrates the odometry itself, so map geometry does not inherit it."""
    pc = settled(NumpyPoseCells, start=(10, 10, 2))
    n = 100
    moved = travel(pc, v, 0.0, n)
    assert low * n * v < np.hypot(*moved[:2]) < n * v
    assert heading_error_deg(moved, 2) < 6.0


@pytest.mark.parametrize("cls", BACKENDS)
def test_pure_rotation_moves_theta_only(cls):
    pc = settled(cls, start=(6, 12, 30))
    dtheta = 2 * np.pi / CFG.ntheta
    moved = travel(pc, 0.0, 0.5 * dtheta, 40)
    assert moved[2] == pytest.approx(20.0, rel=0.02)
    np.testing.assert_allclose(pc.centre[:2], [6, 12], atol=1e-9)
    back = travel(pc, 0.0, -0.5 * dtheta, 40)
    assert back[2] == pytest.approx(-20.0, rel=0.02)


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


@pytest.mark.parametrize("shape,steps", [((21, 21, 36), 1200), ((23, 17, 30), 500)])
def test_taichi_matches_numpy_step_by_step(shape, steps):
    config = replace(CFG, nx=shape[0], ny=shape[1], ntheta=shape[2])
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
