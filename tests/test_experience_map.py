"""Experience map: OpenRatSLAM's create / link / stay logic, and relaxation (against a per-link reference
and on a square loop with a known odometry error)."""

from dataclasses import replace

import numpy as np
import pytest
from brainslam_ti.slam.config import RatSLAMConfig
from brainslam_ti.geometry import wrap_angle
from brainslam_ti.slam.experience_map import ExperienceMap

CFG = RatSLAMConfig()
SHAPE = (CFG.nx, CFG.ny, CFG.ntheta)


def kabsch(a, b):
    """a (N, 2) rigidly moved onto b (least squares)."""
    ca, cb = a.mean(0), b.mean(0)
    u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
    rot = vt.T @ np.diag([1, np.sign(np.linalg.det(vt.T @ u.T))]) @ u.T
    return (a - ca) @ rot.T + cb


def square_walk(em, step_m=0.05, side_m=1.0, scale=1.05, drift_rad=np.radians(0.4), laps=1, compound=True,
                decode_noise_m=0.0, seed=0, decodes=None):
    """Walk a square `laps` times (counter-clockwise from (0, 0) heading east) with odometry that reads every
    step `scale` too long (lap k: scale ** (k + 1), or `scale` on every lap without `compound`) and turns
    `drift_rad` too far per step, one view cell per step (the same cells on every lap), the pose cells
    following the true pose. The decoded positions are the true ones plus white Gaussian noise of s.d.
    `decode_noise_m` per axis (seeded); `decodes`, if a list, receives (node, decoded xy) for every decode
    given to `observe` (node k is the k-th place of the lap). Ends back at (0, 0) heading east. Returns the
    true position of each node."""
    rng = np.random.default_rng(seed)
    per_side = int(round(side_m / step_m))
    per_lap = 4 * per_side
    heading, pos = 0.0, np.zeros(2)
    truth = [pos.copy()]
    em.update(0, pose_cells(pos, heading), 0, 0.0, pos + rng.normal(0, decode_noise_m, 2), heading)
    step = 0
    for lap in range(laps):
        for side in range(4):
            for k in range(per_side):
                turn = np.pi / 2 if (k == 0 and side > 0) else 0.0
                heading += turn
                pos = pos + step_m * np.array([np.cos(heading), np.sin(heading)])
                em.on_odometry((scale ** (lap + 1) if compound else scale) * step_m, turn + drift_rad)
                step += 1
                last = side == 3 and k == per_side - 1
                if last:
                    heading += np.pi / 2  # the last corner, back to heading east
                    em.on_odometry(0.0, np.pi / 2)
                decoded = pos + rng.normal(0, decode_noise_m, 2)
                em.update(step % per_lap, pose_cells(pos, heading), step, float(step), decoded, heading)
                em.observe(decoded)
                if decodes is not None:
                    decodes.append((step % per_lap, decoded))
                if not last and lap == 0:
                    truth.append(pos.copy())
    return np.array(truth)


def pose_cells(pos, heading):
    return np.array([10 + pos[0] / CFG.cell_size_m, 10 + pos[1] / CFG.cell_size_m,
                     (heading % (2 * np.pi)) / (2 * np.pi) * CFG.ntheta])


def closing_gap(em):
    """Distance between where the closing link puts the first node and where it is (m)."""
    a = em.arrays()
    i = int(np.flatnonzero(a["link_target"] == 0)[-1])
    s = a["link_source"][i]
    angle = a["exp_theta"][s] + a["link_heading"][i]
    predicted = np.array([a["exp_x"][s], a["exp_y"][s]]) + a["link_distance"][i] * np.array([np.cos(angle), np.sin(angle)])
    return float(np.hypot(*(predicted - [a["exp_x"][0], a["exp_y"][0]])))


def test_square_loop_closes_after_relaxation():
    em = ExperienceMap(CFG, SHAPE)
    truth = square_walk(em)
    assert em.current == 0 and em.loop_links == 1
    before_gap = closing_gap(em)
    before = em.arrays()
    before_mae = np.linalg.norm(kabsch(np.column_stack([before["exp_x"], before["exp_y"]]), truth) - truth, axis=1).mean()
    assert before_gap > 0.15  # 5 % scale and 0.4 deg/step turn error over 4 m
    em.relax(2000)
    after = em.arrays()
    after_mae = np.linalg.norm(kabsch(np.column_stack([after["exp_x"], after["exp_y"]]), truth) - truth, axis=1).mean()
    assert closing_gap(em) < before_gap / 5
    assert after_mae < before_mae / 2


def test_relaxation_matches_a_per_link_reference_iteration():
    """One vectorised iteration == OpenRatSLAM's per-link update written as a loop, each node's
    correction the weighted mean over its links (weight: the link's number of measurements)."""
    em = ExperienceMap(replace(CFG, position_prior=0.0), SHAPE)
    square_walk(em, laps=2, scale=1.03)
    for k in range(1, 6):  # a third run along part of the first side
        em.on_odometry(0.048, 0.0)
        em.update(k, pose_cells(np.array([0.05 * k, 0.0]), 0.0), 200 + k, 200.0 + k, (0.05 * k, 0.0), 0.0)
    a = em.arrays()
    assert set(a["link_count"]) == {2, 3}  # every link re-measured, five of them twice
    x, y, th = a["exp_x"].copy(), a["exp_y"].copy(), a["exp_theta"].copy()
    sums = np.zeros((len(x), 3))
    weight = np.zeros(len(x))
    for s, d, dist, heading, facing, w in zip(a["link_source"], a["link_target"], a["link_distance"],
                                              a["link_heading"], a["link_facing"], a["link_count"]):
        ex = x[d] - (x[s] + dist * np.cos(th[s] + heading))
        ey = y[d] - (y[s] + dist * np.sin(th[s] + heading))
        ef = wrap_angle(th[d] - (th[s] + facing))
        sums[s] += w * np.array([ex, ey, ef])
        sums[d] -= w * np.array([ex, ey, ef])
        weight[s] += w
        weight[d] += w
    corr = CFG.correction * sums / weight[:, None]
    em.relax(1)
    b = em.arrays()
    np.testing.assert_allclose(b["exp_x"], x + corr[:, 0], atol=1e-12)
    np.testing.assert_allclose(b["exp_y"], y + corr[:, 1], atol=1e-12)
    np.testing.assert_allclose(wrap_angle(b["exp_theta"] - (th + corr[:, 2])), 0.0, atol=1e-12)


def test_repeated_transitions_are_averaged_into_their_link_either_way():
    em = ExperienceMap(CFG, SHAPE)
    here, there = np.array([5.0, 5, 0]), np.array([6.0, 5, 0])
    em.update(0, here, 0, 0.0, (0.0, 0.0), 0.0)
    em.on_odometry(0.10, 0.0)
    assert em.update(1, there, 1, 1.0, (0.10, 0.0), 0.0) == "create"  # link 0 -> 1 measured 0.10 m east
    em.on_odometry(0.14, np.pi)  # turns round; odometry says 0.14 m back, the decode says it is at 0
    assert em.update(0, here, 2, 2.0, (0.0, 0.0), np.pi) == "link"
    em.on_odometry(0.13, np.pi)  # and out again, 0.13 m by odometry
    assert em.update(1, there, 3, 3.0, (0.10, 0.0), 0.0) == "link"
    a = em.arrays()
    assert len(a["link_source"]) == 1 and a["link_count"][0] == 3
    np.testing.assert_allclose(a["link_distance"][0], (0.10 + 0.14 + 0.13) / 3, atol=1e-12)
    np.testing.assert_allclose([a["link_heading"][0], a["link_facing"][0]], 0.0, atol=1e-12)
    plain = ExperienceMap(replace(CFG, link_averaging=False), SHAPE)
    plain.update(0, here, 0, 0.0, (0.0, 0.0), 0.0)
    plain.on_odometry(0.10, 0.0)
    plain.update(1, there, 1, 1.0, (0.10, 0.0), 0.0)
    plain.on_odometry(0.14, np.pi)
    plain.update(0, here, 2, 2.0, (0.0, 0.0), np.pi)
    b = plain.arrays()
    assert b["link_count"][0] == 1 and b["link_distance"][0] == pytest.approx(0.10)  # OpenRatSLAM: the first


def test_tree_is_consistent_and_relaxation_leaves_it_alone():
    em = ExperienceMap(CFG, SHAPE)
    truth = [np.zeros(2)]
    em.update(0, np.zeros(3), 0, 0.0)
    for i in range(1, 30):
        em.on_odometry(0.05, 0.1)
        em.update(i, np.array([i * 0.5, 0, 0]), i, float(i))
    before = em.arrays()
    assert em.relax(10) == 0
    after = em.arrays()
    for key in ("exp_x", "exp_y", "exp_theta"):
        np.testing.assert_array_equal(before[key], after[key])
    # every link reproduces its target exactly
    s, d = before["link_source"], before["link_target"]
    angle = before["exp_theta"][s] + before["link_heading"]
    np.testing.assert_allclose(before["exp_x"][d], before["exp_x"][s] + before["link_distance"] * np.cos(angle), atol=1e-12)
    np.testing.assert_allclose(before["exp_y"][d], before["exp_y"][s] + before["link_distance"] * np.sin(angle), atol=1e-12)
    assert len(truth) == 1 and len(s) == 29


def test_create_link_and_stay_follow_openratslam():
    em = ExperienceMap(replace(CFG, decode_offsets=False), SHAPE)
    assert em.update(0, np.array([5.0, 5, 0]), 0, 0.0) == "create"
    em.on_odometry(0.1, 0.0)
    assert em.update(0, np.array([5.5, 5, 0]), 1, 1.0) == "stay"  # same view cell, pose moved < 2 cells
    assert em.update(0, np.array([7.5, 5, 0]), 2, 2.0) == "create"  # same view cell, moved > 2 cells
    assert em.update(1, np.array([8.0, 5, 0]), 3, 3.0) == "create"  # new view cell
    em.on_odometry(0.3, np.pi)
    assert em.update(0, np.array([5.2, 5, 0]), 4, 4.0) == "link"  # back at view cell 0's first experience
    assert em.current == 0 and em.loop_links == 1
    np.testing.assert_allclose(em.pose(), (0.0, 0.0, 0.0))  # snapped onto experience 0 (no offsets)
    assert em.update(2, np.array([5.2, 5, 0]), 5, 5.0) == "create"
    assert em.update(0, np.array([5.2, 5, 18]), 6, 6.0) == "create"  # facing the other way: no match
    a = em.arrays()
    assert len(a["exp_x"]) == 5
    np.testing.assert_array_equal(a["exp_view_cell"], [0, 0, 1, 2, 0])
    np.testing.assert_array_equal(a["link_source"], [0, 1, 2, 0, 3])
    np.testing.assert_array_equal(a["link_target"], [1, 2, 0, 3, 4])


def test_repeated_transitions_are_linked_once():
    em = ExperienceMap(CFG, SHAPE)
    em.update(0, np.zeros(3), 0, 0.0)
    em.update(1, np.zeros(3), 1, 1.0)
    for i in range(2, 8):
        em.update(i % 2, np.zeros(3), i, float(i))
    assert len(em) == 2 and len(em.arrays()["link_source"]) == 1


def test_decode_offsets_place_the_rat_where_the_decode_says():
    em = ExperienceMap(CFG, SHAPE)
    em.update(0, np.zeros(3), 0, 0.0, (1.0, 2.0), 0.0)
    em.on_odometry(0.2, 0.0)
    em.update(1, np.zeros(3), 1, 1.0, (1.2, 2.0), 0.0)
    em.on_odometry(0.1, np.pi)  # turns round and walks 0.1 m back, but the decode says 0.15 m
    em.update(0, np.array([0, 0, 0.5]), 2, 2.0, (1.05, 2.0), np.pi)
    x, y, theta = em.pose()
    np.testing.assert_allclose((x, y, wrap_angle(theta - np.pi)), (0.05, 0.0, 0.0), atol=1e-12)
    assert em.current == 0
    assert len(em.arrays()["link_source"]) == 1  # 1 -> 0 is the 0 -> 1 link walked backwards: not added


def similarity_scale(a, b):
    """Least-squares scale s of a similarity transform taking a (N, 2) onto b (N, 2)."""
    a, b = a - a.mean(0), b - b.mean(0)
    return float(np.linalg.svd(a.T @ b, compute_uv=False).sum() / np.sum(a**2))


NOISE_M, LAPS = 0.05, 6  # decode noise per axis, and laps (visits of every place)


def noisy_map(scale, prior, laps, decode_offsets=False):
    """The relaxed map (K, 2), its node priors, the true node positions and the decodes of a square walked
    `laps` times with odometry `scale` too long on every lap and decodes NOISE_M off (seed fixed)."""
    em = ExperienceMap(replace(CFG, position_prior=prior, decode_offsets=decode_offsets), SHAPE)
    decodes = []
    truth = square_walk(em, scale=scale, drift_rad=0.0, laps=laps, compound=False, decode_noise_m=NOISE_M, seed=7,
                        decodes=decodes)
    em.relax(3000, only_if_changed=False)
    a = em.arrays()
    assert len(a["exp_x"]) == len(truth)  # one node per place, every later lap closes onto them
    return np.column_stack([a["exp_x"], a["exp_y"]]), em.position_priors()[0], truth, decodes


@pytest.mark.parametrize("scale", [0.9, 1.1])
def test_position_priors_average_noisy_decodes_and_fix_the_map_scale(scale):
    """Odometry 10 % off and decodes with 5 cm noise, the square walked 6 times. Without priors the map keeps
    the odometry's scale. With them each node's prior is the mean of its 6 decodes (NumPy reference), the map
    lands on the truth itself (no alignment) at the scale of the decodes, and its nodes are nearer the truth
    than the single decodes were, by the sqrt(6) of averaging them. (Decode offsets are off here: with them a
    closure's offset cancels the decode's noise against the node's first decode, see the xfail below.)"""
    plain, _, truth, decodes = noisy_map(scale, 0.0, LAPS)
    nodes = np.array([i for i, _ in decodes])
    xy = np.array([d for _, d in decodes])
    single = np.linalg.norm(xy - truth[nodes], axis=1).mean()
    assert single == pytest.approx(NOISE_M * np.sqrt(np.pi / 2), rel=0.1)  # mean norm of 2-D Gaussian noise
    # no priors: pure odometry, exactly its scale, and the decode noise does not enter
    assert similarity_scale(plain, truth) * scale == pytest.approx(1.0, abs=1e-6)
    assert np.linalg.norm(kabsch(plain, truth) - truth, axis=1).mean() > 0.05

    mapped, prior_xy, _, _ = noisy_map(scale, 0.3, LAPS)
    reference = np.array([xy[nodes == k].mean(0) for k in range(len(truth))])
    assert np.bincount(nodes).min() == LAPS
    np.testing.assert_allclose(prior_xy, reference, atol=1e-12)
    averaged = NOISE_M / np.sqrt(LAPS)  # per-axis s.d. of each prior
    assert np.linalg.norm(prior_xy - truth, axis=1).mean() < 1.3 * averaged * np.sqrt(np.pi / 2)

    # scale: noise-free, the weighted least squares balance the links (weight LAPS each, 10 % long) against the
    # priors (0.3 LAPS each), which leaves (scale - 1) * W_link / (W_link + W_prior) of the error; the priors'
    # noise adds a scale error of s.d. averaged / sqrt(sum |truth - centroid|^2)
    spread = np.sum((truth - truth.mean(0)) ** 2)
    w_link, w_prior = len(truth) * 0.05**2, 0.3 * spread
    bias = abs(scale - 1) * w_link / (w_link + w_prior)
    assert bias < 0.003
    assert abs(1 / similarity_scale(mapped, truth) - 1) < bias + 4 * averaged / np.sqrt(spread)
    error = np.linalg.norm(mapped - truth, axis=1).mean()
    assert error < averaged * np.sqrt(np.pi / 2) < single / 2
    # the estimate is linear in the prior noise, whose s.d. falls by sqrt(LAPS) while the weights keep their
    # ratio: one lap's map is sqrt(LAPS) times further off (a prior that kept one decode would not improve)
    one_lap, _, _, _ = noisy_map(scale, 0.3, 1)
    assert error < 1.5 * np.linalg.norm(one_lap - truth, axis=1).mean() / np.sqrt(LAPS)


@pytest.mark.xfail(strict=True, reason="with decode_offsets (the default) a loop closure's offset is the decode "
                   "minus the node's first decode, so observe() gets that first decode back on every visit: the "
                   "priors never average (and the offset links pull the map onto the first lap's decodes)")
def test_position_priors_average_over_visits_with_decode_offsets():
    mapped, prior_xy, truth, _ = noisy_map(1.1, 0.3, LAPS, decode_offsets=True)
    averaged = NOISE_M / np.sqrt(LAPS) * np.sqrt(np.pi / 2)
    assert np.linalg.norm(prior_xy - truth, axis=1).mean() < 1.3 * averaged
    assert np.linalg.norm(mapped - truth, axis=1).mean() < 1.3 * averaged


def test_relaxation_with_priors_matches_a_per_node_reference():
    """One iteration with priors == the per-link update plus, for each node, a pull towards the mean of its
    observed positions weighted by position_prior x its visits (in the same weighted mean)."""
    cfg = replace(CFG, position_prior=0.5)
    em = ExperienceMap(cfg, SHAPE, origin=(0.0, 0.0))
    square_walk(em, laps=2, scale=1.04)
    for k in range(3):  # biased extra observations of the current node
        em.observe((0.02 * k, -0.01))
    a = em.arrays()
    x, y, th = a["exp_x"].copy(), a["exp_y"].copy(), a["exp_theta"].copy()
    prior_xy, prior_w = em.position_priors()
    visits = np.full(len(x), 2.0)  # once per lap, and the start node also at the very start
    visits[0] = 3.0
    np.testing.assert_allclose(prior_w, cfg.position_prior * visits)
    sums = np.zeros((len(x), 3))
    weight = prior_w.copy()
    sums[:, :2] = prior_w[:, None] * (prior_xy - np.column_stack([x, y]))
    for s, d, dist, heading, facing, w in zip(a["link_source"], a["link_target"], a["link_distance"],
                                              a["link_heading"], a["link_facing"], a["link_count"]):
        e = np.array([x[d] - (x[s] + dist * np.cos(th[s] + heading)), y[d] - (y[s] + dist * np.sin(th[s] + heading)),
                      wrap_angle(th[d] - (th[s] + facing))])
        sums[s] += w * e
        sums[d] -= w * e
        weight[s] += w
        weight[d] += w
    corr = cfg.correction * sums / np.maximum(weight, 1.0)[:, None]
    em.relax(1, only_if_changed=False)
    b = em.arrays()
    np.testing.assert_allclose(b["exp_x"], x + corr[:, 0], atol=1e-12)
    np.testing.assert_allclose(b["exp_y"], y + corr[:, 1], atol=1e-12)
    np.testing.assert_allclose(wrap_angle(b["exp_theta"] - (th + corr[:, 2])), 0.0, atol=1e-12)
