"""Experience map: nodes (x, y, theta, view cell) joined by odometry links, with graph relaxation.

Creation and linking follow OpenRatSLAM. Odometry (vtrans m, vrot rad) accumulates from the current
experience in the map frame. Each step, with the active view cell V and the pose-cell centre P:
  - V has no experience yet: create one (linked from the current one);
  - V changed, or P is more than `exp_delta_pc` cells from the current experience's pose: among V's other
    experiences take the nearest in pose-cell space; within the threshold, link the current experience to it
    and make it current (a loop closure); otherwise create a new experience;
  - else stay.
A new experience sits at the current experience plus the accumulated odometry. On a loop closure the rat
is placed at the matched experience plus an offset (`ExperienceMap._close_loop`). A link stores the target's
position in its source's frame (reported as distance and heading relative to the source's facing), the
facing change, the time between them and how many measurements it holds: with `link_averaging` every later
transition between the same two experiences (either way) is folded into a running mean. Relaxation moves
both ends of every link towards agreement by `correction` of the error per iteration, the update of
OpenRatSLAM applied to all links at once (Jacobi) and averaged over each node's links (weighted by their
measurement counts with `link_averaging`), which keeps it stable whatever a node's degree. With
`position_prior` > 0 every node also has a unary term: the mean of the decoded positions observed while it
was the current experience, each moved back by the odometry since the node (`observe`), weighted by
position_prior times its number of visits; the map frame is then the world frame (the first node sits at
the first decode). A call runs only after a change to the graph's loops (a loop-closing link, or a
re-measured link), for at most the given iterations (fewer once the residuals fall below `RELAX_TOL_M`).
"""

from __future__ import annotations

import numpy as np

from ..geometry import wrap_angle
from .config import RatSLAMConfig
from .posecells import circular_distance
from .viewcells import GrowingArray

RELAX_TOL_M = 1e-6  # residuals (m, and rad) below this are treated as converged


class ExperienceMap:
    """The experience graph. `shape` is the pose grid (for wrapped pose-cell distances), `facing` the
    initial map-frame heading (rad), `origin` the first node's position (m)."""

    def __init__(self, config: RatSLAMConfig, shape, facing: float = 0.0, origin=(0.0, 0.0)) -> None:
        self.config = config
        self.shape = np.asarray(shape, dtype=np.float64)
        self._x, self._y, self._th = GrowingArray(), GrowingArray(), GrowingArray()
        self._pc = GrowingArray((3,))
        self._vc = GrowingArray(dtype=np.int64)
        self._step = GrowingArray(dtype=np.int64)
        self._decoded = GrowingArray((3,))  # decode (x m, y m, direction rad) at each experience's creation
        self._src, self._dst = GrowingArray(dtype=np.int64), GrowingArray(dtype=np.int64)
        # each link: target position in the source's frame (m), facing change (rad), time (s), measurements
        self._lx, self._ly, self._facing, self._dt = GrowingArray(), GrowingArray(), GrowingArray(), GrowingArray()
        self._count = GrowingArray()
        # position prior per node: summed implied positions (m), their number, and the node's visits
        self._prior_sum, self._prior_n, self._visits = GrowingArray((2,)), GrowingArray(), GrowingArray()
        self.origin = (float(origin[0]), float(origin[1]))
        self._by_view: dict[int, list[int]] = {}
        self._linked: dict[tuple[int, int], int] = {}
        self.current = -1
        self._prev_view = -1
        self._since = 0.0
        self.accum = np.zeros(2)
        self.facing = float(facing)
        self._dirty = False
        self._link_total = None
        self.loop_links = 0

    def __len__(self) -> int:
        return self._x.size

    # ---- odometry and pose -------------------------------------------------------------------------------
    def on_odometry(self, vtrans: float, vrot: float) -> None:
        """Accumulate one step of odometry: rotate by vrot (rad), then move vtrans (m) along the new facing."""
        self.facing = float(wrap_angle(self.facing + vrot))
        self.accum += vtrans * np.array([np.cos(self.facing), np.sin(self.facing)])

    def pose(self) -> tuple[float, float, float]:
        """Current map pose (x m, y m, theta rad): the current experience plus the odometry since it."""
        c = self.current
        return self._x.data[c] + self.accum[0], self._y.data[c] + self.accum[1], self.facing

    def local_offset(self) -> tuple[float, float, float]:
        """The odometry since the current experience in that experience's own frame (dx, dy m, dtheta rad),
        so a pose can be rebuilt after relaxation has moved and turned the experience."""
        th = self._th.data[self.current]
        c, s = np.cos(th), np.sin(th)
        dx, dy = self.accum
        return c * dx + s * dy, -s * dx + c * dy, float(wrap_angle(self.facing - th))

    def observe(self, decoded_xy) -> None:
        """A decoded position (x, y) m of the current step: with the odometry since the current experience
        taken off, a measurement of that experience's own position (for `position_prior`)."""
        if self.current >= 0:
            self._prior_sum.data[self.current] += np.asarray(decoded_xy, dtype=np.float64) - self.accum
            self._prior_n.data[self.current] += 1.0

    # ---- graph building ----------------------------------------------------------------------------------
    def update(self, view_cell: int, pc_centre: np.ndarray, step: int, t: float,
               decoded_xy=(0.0, 0.0), decoded_direction: float = 0.0) -> str:
        """Create, link or keep the current experience; returns 'create', 'link' or 'stay'.

        decoded_xy (m) and decoded_direction (rad) are this step's decode, kept with a new experience and,
        with `decode_offsets`, used as the pose offset on a loop closure."""
        view_changed = view_cell != self._prev_view
        self._prev_view = view_cell
        decoded = (float(decoded_xy[0]), float(decoded_xy[1]), float(decoded_direction))
        candidates = self._by_view.get(view_cell, [])
        if not candidates:
            self._create(view_cell, pc_centre, step, t, decoded)
            return "create"
        if view_changed or self._pc_distance(pc_centre, [self.current])[0] > self.config.exp_delta_pc:
            others = [e for e in candidates if e != self.current]
            if others:
                dist = self._pc_distance(pc_centre, others)
                best = int(np.argmin(dist))
                if dist[best] < self.config.exp_delta_pc:
                    self._close_loop(others[best], t, decoded)
                    return "link"
            self._create(view_cell, pc_centre, step, t, decoded)
            return "create"
        return "stay"

    def _pc_distance(self, pc_centre, experiences) -> np.ndarray:
        delta = circular_distance(self._pc.data[experiences], np.asarray(pc_centre), self.shape)
        return np.sqrt(np.sum(delta**2, axis=1))

    def _create(self, view_cell, pc_centre, step, t, decoded) -> None:
        if self.current < 0:
            x, y = self.origin
        else:
            x, y = self._x.data[self.current] + self.accum[0], self._y.data[self.current] + self.accum[1]
        new = self._x.append(x)
        self._y.append(y)
        self._th.append(self.facing)
        self._pc.append(pc_centre)
        self._vc.append(view_cell)
        self._step.append(step)
        self._decoded.append(decoded)
        self._prior_sum.append((0.0, 0.0))
        self._prior_n.append(0.0)
        self._visits.append(0.0)
        self._by_view.setdefault(view_cell, []).append(new)
        if self.current >= 0:
            self._link(self.current, new, self.accum, self.facing, t, closes_loop=False)
        self._set_current(new, np.zeros(2), 0.0, t)

    def _closure_offset(self, e: int, decoded) -> tuple[np.ndarray, float]:
        """Where the rat is relative to experience e on a loop closure into it: map offset (2,) m, turn rad.

        Zero as in OpenRatSLAM, or with `decode_offsets` the difference between this decode and e's own
        decode (rotated from the world into the map frame by the current map-facing minus decoded-direction),
        the position analogue of OpenRatSLAM's template rotation."""
        if not self.config.decode_offsets:
            return np.zeros(2), 0.0
        ex, ey, edir = self._decoded.data[e]
        rot = self.facing - decoded[2]
        c, s = np.cos(rot), np.sin(rot)
        wx, wy = decoded[0] - ex, decoded[1] - ey
        return np.array([c * wx - s * wy, s * wx + c * wy]), float(wrap_angle(decoded[2] - edir))

    def _close_loop(self, e: int, t: float, decoded) -> None:
        """Link the current experience to experience e, which the rat is back at (at `_closure_offset`
        from it), and make e current."""
        offset, turn = self._closure_offset(e, decoded)
        # where e lies from the current experience, and which way e faces
        self._link(self.current, e, self.accum - offset, self.facing - turn, t, closes_loop=True)
        self._set_current(e, offset, turn, t)

    def _link(self, a: int, b: int, delta, facing_b: float, t: float, closes_loop: bool) -> None:
        """Link a -> b: b lies at map displacement `delta` (m) from a and faces `facing_b` (rad).

        A pair already linked (either way) gets no second link; with `link_averaging` the measurement is
        folded into the link's running mean instead (a b -> a one turned round into a -> b first)."""
        th = self._th.data[a]
        c, s = np.cos(th), np.sin(th)
        lx, ly = c * delta[0] + s * delta[1], -s * delta[0] + c * delta[1]
        turn = float(wrap_angle(facing_b - th))
        k = self._linked.get((a, b))
        if k is None and (b, a) in self._linked:
            k = self._linked[(b, a)]
            c, s = np.cos(turn), np.sin(turn)  # the reverse link is at -R(-turn) (lx, ly), turning by -turn
            lx, ly, turn = -(c * lx + s * ly), -(-s * lx + c * ly), -turn
        if k is not None:
            if self.config.link_averaging:
                n = self._count.data[k] + 1.0
                self._lx.data[k] += (lx - self._lx.data[k]) / n
                self._ly.data[k] += (ly - self._ly.data[k]) / n
                mean = self._facing.data[k]
                self._facing.data[k] = float(wrap_angle(mean + wrap_angle(turn - mean) / n))
                self._count.data[k] = n
                self._link_total = None
                self._dirty = True
            return
        self._linked[(a, b)] = self._src.append(a)
        self._dst.append(b)
        self._lx.append(lx)
        self._ly.append(ly)
        self._facing.append(turn)
        self._dt.append(t - self._since)
        self._count.append(1.0)
        self._link_total = None
        if closes_loop:
            self.loop_links += 1
            self._dirty = True

    def _set_current(self, e: int, offset, turn: float, t: float) -> None:
        self._visits.data[e] += 1.0
        self._dirty |= self.config.position_prior > 0  # a visit adds to e's prior
        self.current = e
        self.accum = np.array(offset, dtype=np.float64)
        self.facing = float(wrap_angle(self._th.data[e] + turn))
        self._since = t

    # ---- relaxation ---------------------------------------------------------------------------------------
    def _relax_operators(self):
        """Per-topology constants: each node's summed link weight (n,), the link weights (L,), and the scatter
        index (6L,) that adds each link's weighted error to its source's x/y/theta rows and subtracts it from
        its target's."""
        if self._link_total is None:
            src, dst, w = self._src.view, self._dst.view, self._weights()
            n = len(self)
            self._link_total = np.bincount(src, w, n) + np.bincount(dst, w, n)
            rows = n * np.arange(3)[:, None]
            self._scatter = np.concatenate([(rows + src).ravel(), (rows + dst).ravel()])
        return self._link_total, self._weights(), self._scatter

    def position_priors(self) -> tuple[np.ndarray, np.ndarray]:
        """(K, 2) mean implied position (m) of each node and (K,) its prior weight (0 for a node with no
        observation, and for all with `position_prior` = 0)."""
        n = self._prior_n.view
        weight = self.config.position_prior * self._visits.view * (n > 0)
        return self._prior_sum.view / np.maximum(n, 1.0)[:, None], weight

    def _weights(self) -> np.ndarray:
        """(L,) relaxation weight of each link: its number of measurements with `link_averaging`, else 1."""
        return self._count.view if self.config.link_averaging else np.ones(self._count.size)

    def relax(self, loops: int, only_if_changed: bool = True) -> int:
        """Up to `loops` relaxation iterations (stops early once converged), by default only if the graph's
        loops changed since the last call; returns how many ran."""
        if loops <= 0 or (only_if_changed and not self._dirty) or len(self._src.view) == 0:
            return 0
        self._dirty = False  # the next change to the graph starts another round
        link_total, weight, scatter = self._relax_operators()
        prior_xy, prior_w = self.position_priors()
        gain = np.tile(self.config.correction / np.maximum(link_total + prior_w, 1.0), 3)
        use_prior = bool(prior_w.any())
        src, dst, facing, lx, ly = self._src.view, self._dst.view, self._facing.view, self._lx.view, self._ly.view
        n = len(self)
        state = np.stack([self._x.view, self._y.view, self._th.view])  # (3, n)
        flat = state.reshape(-1)
        signed = np.empty((2, 3, src.size))  # weighted errors, + for the sources and - for the targets
        done = 0
        while done < loops:
            th = state[2].take(src)
            c, s = np.cos(th), np.sin(th)
            error = state.take(dst, axis=1)
            error -= state.take(src, axis=1)
            error[0] -= c * lx - s * ly
            error[1] -= s * lx + c * ly
            error[2] = wrap_angle(error[2] - facing)
            pull = (prior_xy.T - state[:2]) * prior_w if use_prior else None
            if np.abs(error).max() < RELAX_TOL_M and (pull is None or np.abs(pull).max() < RELAX_TOL_M):
                break
            # the source moves towards the error, the target away from it, each by its node's share
            np.multiply(error, weight, out=signed[0])
            np.negative(signed[0], out=signed[1])
            step = np.bincount(scatter, signed.reshape(-1), 3 * n)
            if pull is not None:
                step[:2 * n] += pull.reshape(-1)
            flat += gain * step
            done += 1
        self._x.data[:n], self._y.data[:n], self._th.data[:n] = state[0], state[1], wrap_angle(state[2])
        return done

    # ---- read-out -----------------------------------------------------------------------------------------
    def arrays(self) -> dict[str, np.ndarray]:
        """Plain copies of the node and link arrays."""
        return {
            "exp_x": self._x.view.copy(), "exp_y": self._y.view.copy(), "exp_theta": self._th.view.copy(),
            "exp_pc": self._pc.view.copy(), "exp_view_cell": self._vc.view.copy(),
            "exp_step": self._step.view.copy(),
            "link_source": self._src.view.copy(), "link_target": self._dst.view.copy(),
            "link_distance": np.hypot(self._lx.view, self._ly.view),
            "link_heading": np.arctan2(self._ly.view, self._lx.view),
            "link_facing": self._facing.view.copy(), "link_time": self._dt.view.copy(),
            "link_count": self._count.view.astype(np.int64),
        }

    def node_xy_theta(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Views (K,) of the node positions (m) and facings (rad)."""
        return self._x.view, self._y.view, self._th.view
