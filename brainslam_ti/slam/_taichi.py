"""The only module that imports Taichi: initialisation and the pose-cell step kernel.

`ti.init(arch=ti.cpu, offline_cache=True)` runs once, when this module is first imported (set
TI_CPU_MAX_NUM_THREADS or TI_DEBUG=1 in the environment beforehand to change the runtime).

The kernel works in place on one flat float64 NumPy array S (integers are stored as exact float values
and read with `_int`; updates of S are written as explicit read-add-write, because `S[i] += v` would
compile to an atomic add). `allocate` lays it out: a header of sizes and offsets, the dense activity P
(nx*ny*ntheta, C order), three scratch buffers of the same size, the 1D kernels, per-axis cos/sin,
parameter / output slots (inputs, centre, frame offset), the active box, per-axis occupancy, per-axis tap
tables, per-layer moves and the state (injection, re-seed cell, counters).

A step never touches the whole grid. The active box B is the smallest wrapped (x, y, theta) box holding
every non-zero cell (from per-axis occupancy); the excited support R is B grown by the excitation radius.
Every phase works in box-local frames: load B, three separable excitation passes B -> R, the box O of R
where the excitation exceeds psi (nothing else can survive the global inhibition), three separable
inhibition passes R -> O followed by global inhibition and the sum on O, then one fused normalise + rotate
+ translate scatter from O back into P that also records the new occupancy, the new box, and the centre
search over it. The step is one kernel launch of three serial tasks: no float atomics and no reduction whose
order depends on the thread count. Path integration follows posecells.py's moving grid frame: the kernel
advances the frame offset, rolls theta by whole cells and gives each layer its residual move.

The excitation and inhibition sizes are compile-time (template) arguments, so the taps unroll; one
compiled kernel per (exc_size, inh_size), kept in the offline cache.

Launch cost: a plain kernel call (`run_step(S)`) spends ~20-30 us in Taichi's Python dispatch (argument
type lookup, launch-context set-up, cache lookup) around a launch of under 1 us (serialized tasks). S never
moves, so `launcher(S)` builds the launch context once and returns a callable that only launches; it falls
back to the plain call if Taichi's internals differ from 1.7.4's (the last release).
"""

import functools
import os

import numpy as np

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
import taichi as ti  # noqa: E402

ti.init(arch=ti.cpu, default_fp=ti.f64, offline_cache=True, log_level=ti.WARN)

F64 = ti.types.ndarray(dtype=ti.f64, ndim=1)

# header slots: sizes, then offsets of the regions in S
(H_NX, H_NY, H_NT, H_NMAX, H_KE, H_KI, H_WIN,
 H_FA, H_FB, H_FC, H_FWE, H_FWI, H_FAXIS, H_FLAYER, H_FPAR,
 H_IBOX, H_IOCC, H_IEXC, H_IINH, H_ILAYER, H_ISTATE, HEADER) = range(22)
P0 = HEADER  # the activity P starts right after the header
# parameter / output slots (offsets from H_FPAR): inputs, centre (continuous), frame offset, theta roll
P_VTRANS, P_VROT, P_ENERGY, P_PSI, P_CX, P_CY, P_CT, P_TOTAL, P_OX, P_OY, P_OT, P_ROLL, N_PAR = range(13)
# state slots (offsets from H_ISTATE)
S_INJECT, S_IX, S_IY, S_IT, S_SEEDX, S_SEEDY, S_SEEDT, S_RESEEDS, S_RESEEDED, S_ACTIVE, N_STATE = range(11)
# box slots (offsets from H_IBOX): start and width of B per axis, then of R per axis, then of O per axis
# (O's start is R-local)
N_BOX = 18


def allocate(shape, w_exc, w_inh, window, axis_cos, axis_sin, psi, start_cell, offset, centre):
    """The flat state array S for one pose-cell network with one unit of activity at `start_cell`, the
    frame `offset` (3,) and the continuous `centre` (3,) (start_cell + offset, wrapped)."""
    nx, ny, nt = shape
    n = nx * ny * nt
    nmax = max(shape)
    ke, ki = len(w_exc), len(w_inh)
    sizes = [("HEAD", HEADER), ("P", n), ("A", n), ("B", n), ("C", n), ("WE", ke), ("WI", ki),
             ("AXIS", 6 * nmax), ("LAYER", 2 * nt), ("PAR", N_PAR), ("BOX", N_BOX),
             ("OCC", 3 * nmax), ("EXC", 3 * nmax * ke), ("INH", 3 * nmax * ki), ("ILAYER", 2 * nt),
             ("STATE", N_STATE)]
    off = dict(zip([k for k, _ in sizes], np.cumsum([0] + [s for _, s in sizes])[:-1].tolist()))
    S = np.zeros(sum(s for _, s in sizes), dtype=np.float64)
    S[[H_NX, H_NY, H_NT, H_NMAX, H_KE, H_KI, H_WIN]] = [nx, ny, nt, nmax, ke, ki, window]
    slots = [H_FA, H_FB, H_FC, H_FWE, H_FWI, H_FAXIS, H_FLAYER, H_FPAR,
             H_IBOX, H_IOCC, H_IEXC, H_IINH, H_ILAYER, H_ISTATE]
    names = ["A", "B", "C", "WE", "WI", "AXIS", "LAYER", "PAR",
             "BOX", "OCC", "EXC", "INH", "ILAYER", "STATE"]
    S[slots] = [off[k] for k in names]
    S[off["WE"]:off["WE"] + ke] = w_exc
    S[off["WI"]:off["WI"] + ki] = w_inh
    for a in range(3):
        base = off["AXIS"] + 2 * a * nmax
        S[base:base + shape[a]] = axis_cos[a]
        S[base + nmax:base + nmax + shape[a]] = axis_sin[a]
    S[off["PAR"] + P_PSI] = psi
    S[off["PAR"] + P_CX:off["PAR"] + P_CT + 1] = centre
    S[off["PAR"] + P_OX:off["PAR"] + P_OT + 1] = offset
    sx, sy, st = start_cell
    S[P0 + (sx * ny + sy) * nt + st] = 1.0
    for a, c in enumerate(start_cell):
        S[off["OCC"] + a * nmax + c] = 1
    S[off["STATE"] + S_SEEDX:off["STATE"] + S_SEEDT + 1] = start_cell
    return S


@ti.func
def _int(S: ti.template(), k):
    """An integer slot of S."""
    return ti.cast(S[k], ti.i32)


@ti.func
def _wrap(v, n):
    """v mod n for v in [-n, 2n), without a division."""
    r = v
    if r < 0:
        r += n
    elif r >= n:
        r -= n
    return r


@ti.func
def _box_from_occupancy(S: ti.template()):
    """B per axis = the shortest wrapped arc holding every occupied coordinate (the largest gap left out)."""
    nmax = _int(S, H_NMAX)
    for a in range(3):
        n = _int(S, H_NX + a)
        occ = _int(S, H_IOCC) + a * nmax
        first = -1
        for c in range(n):
            if first < 0 and _int(S, occ + c) != 0:
                first = c
        if first < 0:
            first = 0
        best_gap = 0
        best_start = first
        run = 0
        for m in range(1, n + 1):
            c = _wrap(first + m, n)
            if _int(S, occ + c) == 0:
                run += 1
            else:
                if run > best_gap:
                    best_gap = run
                    best_start = c
                run = 0
        S[_int(S, H_IBOX) + 2 * a] = best_start
        S[_int(S, H_IBOX) + 2 * a + 1] = n - best_gap


@ti.func
def _frames_and_tables(S: ti.template()):
    """R (B grown by the excitation radius, capped at the axis) and the per-axis tap tables.

    exc[a][i][q]: B-local source of R-local output i for excitation tap q (-1: outside B, i.e. zero);
    inh[a][i][q]: R-local source of R-local output i for inhibition tap q (-1: outside R).
    """
    nmax = _int(S, H_NMAX)
    ke = _int(S, H_KE)
    ki = _int(S, H_KI)
    he = ke // 2
    hi = ki // 2
    box = _int(S, H_IBOX)
    for a in range(3):
        n = _int(S, H_NX + a)
        sb = _int(S, box + 2 * a)
        wb = _int(S, box + 2 * a + 1)
        sr = 0
        wr = n
        if wb + 2 * he < n:
            sr = (sb - he) % n
            wr = wb + 2 * he
        S[box + 6 + 2 * a] = sr
        S[box + 6 + 2 * a + 1] = wr
        exc = _int(S, H_IEXC) + a * nmax * ke
        inh = _int(S, H_IINH) + a * nmax * ki
        for i in range(wr):
            for q in range(ke):
                local = (sr + i + q - he - sb) % n
                S[exc + i * ke + q] = local if local < wb else -1
            for q in range(ki):
                local = (i + q - hi) % n
                S[inh + i * ki + q] = local if local < wr else -1


@ti.func
def _separable_pass(S: ti.template(), src, dst, d0, d1, d2, wout, table, k: ti.template(), w,
                    axis: ti.template()):
    """dst = 1D correlation of src (dims d0, d1, d2) along `axis`, whose output width is `wout`.

    The k taps are unrolled (k is a compile-time size): per output row its sources and weights sit in
    registers (a tap outside the source gets weight 0 and source 0, adding an exact 0.0), and each output
    sums its taps in tap order in a register, then is stored once.
    """
    weights = ti.Vector([S[w + q] for q in ti.static(range(k))])
    for i in range(wout):
        src_q = ti.Vector([0] * k)
        w_q = ti.Vector([0.0] * k)
        for q in ti.static(range(k)):
            s = _int(S, table + i * k + q)
            if s >= 0:
                src_q[q] = s
                w_q[q] = weights[q]
        if ti.static(axis == 0):
            plane = d1 * d2
            for j in range(plane):
                acc = 0.0
                for q in ti.static(range(k)):
                    acc += w_q[q] * S[src + src_q[q] * plane + j]
                S[dst + i * plane + j] = acc
        if ti.static(axis == 1):
            for j0 in range(d0):
                out = dst + (j0 * wout + i) * d2
                for j2 in range(d2):
                    acc = 0.0
                    for q in ti.static(range(k)):
                        acc += w_q[q] * S[src + (j0 * d1 + src_q[q]) * d2 + j2]
                    S[out + j2] = acc
        if ti.static(axis == 2):
            for line in range(d0 * d1):
                acc = 0.0
                for q in ti.static(range(k)):
                    acc += w_q[q] * S[src + line * d2 + src_q[q]]
                S[dst + line * wout + i] = acc


@ti.func
def _add(S: ti.template(), x, y, t, value):
    """Add `value` to P at global cell (x, y, t) and mark the cell's x, y and theta occupied."""
    ny, nt, nmax = _int(S, H_NY), _int(S, H_NT), _int(S, H_NMAX)
    occ = _int(S, H_IOCC)
    S[P0 + (x * ny + y) * nt + t] = S[P0 + (x * ny + y) * nt + t] + value
    S[occ + x] = 1
    S[occ + nmax + y] = 1
    S[occ + 2 * nmax + t] = 1


@ti.func
def _deposit(S: ti.template(), gx, gy, gt, value):
    """Roll theta by whole cells, then move `value` from global cell (gx, gy, gt) by its layer's move into
    P (four-neighbour weights), recording the occupancy."""
    nx, ny, nt = _int(S, H_NX), _int(S, H_NY), _int(S, H_NT)
    tt = (gt + _int(S, _int(S, H_FPAR) + P_ROLL)) % nt
    ix = _int(S, _int(S, H_ILAYER) + tt)
    iy = _int(S, _int(S, H_ILAYER) + nt + tt)
    fx = S[_int(S, H_FLAYER) + tt]
    fy = S[_int(S, H_FLAYER) + nt + tt]
    for a in range(2):
        x = _wrap(gx + ix + a, nx)
        wx = (1.0 - fx) if a == 0 else fx
        for b in range(2):
            y = _wrap(gy + iy + b, ny)
            wy = (1.0 - fy) if b == 0 else fy
            add = value * wx * wy
            if add > 0:
                _add(S, x, y, tt, add)


@ti.func
def _inject(S: ti.template()):
    """Add the view-cell energy to its cell and mark that cell occupied."""
    st = _int(S, H_ISTATE)
    if _int(S, st + S_INJECT) != 0:
        _add(S, _int(S, st + S_IX), _int(S, st + S_IY), _int(S, st + S_IT), S[_int(S, H_FPAR) + P_ENERGY])


@ti.func
def _load_box(S: ti.template()):
    """Copy P over B into buffer A (B frame) and clear it there: P is then zero everywhere."""
    nx, ny, nt = _int(S, H_NX), _int(S, H_NY), _int(S, H_NT)
    box = _int(S, H_IBOX)
    fa = _int(S, H_FA)
    sb0, wb0, sb1, wb1, sb2, wb2 = (_int(S, box), _int(S, box + 1), _int(S, box + 2), _int(S, box + 3),
                                    _int(S, box + 4), _int(S, box + 5))
    for i0 in range(wb0):
        g0 = _wrap(sb0 + i0, nx)
        for i1 in range(wb1):
            g1 = _wrap(sb1 + i1, ny)
            for i2 in range(wb2):
                g = (g0 * ny + g1) * nt + _wrap(sb2 + i2, nt)
                S[fa + (i0 * wb1 + i1) * wb2 + i2] = S[P0 + g]
                S[P0 + g] = 0.0


@ti.func
def _excite_inhibit(S: ti.template(), ke: ti.template(), ki: ti.template()):
    """E = W_E * P (B -> R, into C); O = the box of R where E > psi; then A = max(E - W_I * E - psi, 0)
    on O (O frame); the total goes to P_TOTAL.

    Outside O the result is 0 without computing W_I * E: it is >= 0, so E - W_I * E - psi <= E - psi <= 0.
    The inhibition passes shrink the domain axis by axis (R -> O), each output still summing the same taps
    in the same order as a pass over all of R.
    """
    nmax = _int(S, H_NMAX)
    fa, fb, fc = _int(S, H_FA), _int(S, H_FB), _int(S, H_FC)
    box = _int(S, H_IBOX)
    wb0, wb1, wb2 = _int(S, box + 1), _int(S, box + 3), _int(S, box + 5)
    wr0, wr1, wr2 = _int(S, box + 7), _int(S, box + 9), _int(S, box + 11)
    exc, inh = _int(S, H_IEXC), _int(S, H_IINH)
    psi = S[_int(S, H_FPAR) + P_PSI]
    _separable_pass(S, fa, fb, wb0, wb1, wb2, wr0, exc, ke, _int(S, H_FWE), 0)
    _separable_pass(S, fb, fa, wr0, wb1, wb2, wr1, exc + nmax * ke, ke, _int(S, H_FWE), 1)
    _separable_pass(S, fa, fc, wr0, wr1, wb2, wr2, exc + 2 * nmax * ke, ke, _int(S, H_FWE), 2)
    lo = ti.Vector([wr0, wr1, wr2])
    hi = ti.Vector([-1, -1, -1])
    for i0 in range(wr0):
        for i1 in range(wr1):
            for i2 in range(wr2):
                if S[fc + (i0 * wr1 + i1) * wr2 + i2] > psi:
                    lo = ti.min(lo, ti.Vector([i0, i1, i2]))
                    hi = ti.max(hi, ti.Vector([i0, i1, i2]))
    wo = ti.max(hi - lo + 1, 0)
    for a in ti.static(range(3)):
        S[box + 12 + 2 * a] = lo[a] if wo[a] > 0 else 0
        S[box + 12 + 2 * a + 1] = wo[a]
    _separable_pass(S, fc, fa, wr0, wr1, wr2, wo[0], inh + lo[0] * ki, ki, _int(S, H_FWI), 0)
    _separable_pass(S, fa, fb, wo[0], wr1, wr2, wo[1], inh + (nmax + lo[1]) * ki, ki, _int(S, H_FWI), 1)
    _separable_pass(S, fb, fa, wo[0], wo[1], wr2, wo[2], inh + (2 * nmax + lo[2]) * ki, ki, _int(S, H_FWI), 2)
    total = 0.0
    for j0 in range(wo[0]):
        for j1 in range(wo[1]):
            for j2 in range(wo[2]):
                i = (j0 * wo[1] + j1) * wo[2] + j2
                p = S[fc + ((lo[0] + j0) * wr1 + lo[1] + j1) * wr2 + lo[2] + j2] - S[fa + i] - psi
                if p > 0:
                    total += p
                else:
                    p = 0.0
                S[fa + i] = p
    S[_int(S, H_FPAR) + P_TOTAL] = total


@ti.func
def _snap(v):
    """posecells.SNAP: rounding residue counts as 0."""
    return 0.0 if ti.abs(v) < 1e-12 else v


@ti.func
def _plan_motion(S: ti.template()):
    """Advance the frame offset (posecells.NumpyPoseCells._plan_motion): the whole-cell theta roll, and per
    layer the whole-cell move (reduced to [0, n)) and sub-cell fraction along x and y."""
    nx, ny, nt = _int(S, H_NX), _int(S, H_NY), _int(S, H_NT)
    par = _int(S, H_FPAR)
    vtrans = S[par + P_VTRANS]
    vrot = S[par + P_VROT]
    dtheta = 2.0 * np.pi / nt
    turned = S[par + P_OT] + vrot
    roll = ti.floor(turned + 0.5)
    S[par + P_OT] = turned - roll
    S[par + P_ROLL] = roll % nt
    heading = (S[par + P_CT] + vrot) * dtheta
    common_x = vtrans * _snap(ti.cos(heading))
    common_y = vtrans * _snap(ti.sin(heading))
    moved_x = S[par + P_OX] + common_x
    moved_y = S[par + P_OY] + common_y
    whole_x = ti.floor(moved_x + 0.5)
    whole_y = ti.floor(moved_y + 0.5)
    S[par + P_OX] = moved_x - whole_x
    S[par + P_OY] = moved_y - whole_y
    for k in range(nt):
        layer = (k + S[par + P_OT]) * dtheta
        dx = whole_x + _snap(vtrans * _snap(ti.cos(layer)) - common_x)
        dy = whole_y + _snap(vtrans * _snap(ti.sin(layer)) - common_y)
        fx0 = ti.floor(dx)
        fy0 = ti.floor(dy)
        S[_int(S, H_ILAYER) + k] = ti.cast(fx0, ti.i32) % nx
        S[_int(S, H_ILAYER) + nt + k] = ti.cast(fy0, ti.i32) % ny
        S[_int(S, H_FLAYER) + k] = dx - fx0
        S[_int(S, H_FLAYER) + nt + k] = dy - fy0


@ti.func
def _path_integrate(S: ti.template()):
    """Normalise + rotate + translate A (O frame) into P, or re-seed if nothing survived."""
    nx, ny, nt, nmax = _int(S, H_NX), _int(S, H_NY), _int(S, H_NT), _int(S, H_NMAX)
    box = _int(S, H_IBOX)
    fa = _int(S, H_FA)
    st = _int(S, H_ISTATE)
    occ = _int(S, H_IOCC)
    s0, s1, s2 = (_int(S, box + 6) + _int(S, box + 12), _int(S, box + 8) + _int(S, box + 14),
                  _int(S, box + 10) + _int(S, box + 16))
    wo0, wo1, wo2 = _int(S, box + 13), _int(S, box + 15), _int(S, box + 17)
    total = S[_int(S, H_FPAR) + P_TOTAL]
    for i in range(3 * nmax):
        S[occ + i] = 0
    S[st + S_RESEEDED] = 0
    if total > 0:
        for i0 in range(wo0):
            g0 = _wrap(s0 + i0, nx)
            for i1 in range(wo1):
                g1 = _wrap(s1 + i1, ny)
                for i2 in range(wo2):
                    p = S[fa + (i0 * wo1 + i1) * wo2 + i2]
                    if p > 0:
                        _deposit(S, g0, g1, _wrap(s2 + i2, nt), p / total)
    else:
        S[st + S_RESEEDS] = _int(S, st + S_RESEEDS) + 1
        S[st + S_RESEEDED] = 1
        _deposit(S, _int(S, st + S_SEEDX), _int(S, st + S_SEEDY), _int(S, st + S_SEEDT), 1.0)


@ti.func
def _centre(S: ti.template()):
    """Arg-max over B (ties: lowest flat index), circular mean per axis over the window around it (the
    grid centre; plus the frame offset: the continuous centre), and the re-seed cell (the grid centre
    rounded) for a later all-dead step."""
    nx, ny, nt, nmax = _int(S, H_NX), _int(S, H_NY), _int(S, H_NT), _int(S, H_NMAX)
    box = _int(S, H_IBOX)
    st = _int(S, H_ISTATE)
    par = _int(S, H_FPAR)
    sb0, wb0, sb1, wb1, sb2, wb2 = (_int(S, box), _int(S, box + 1), _int(S, box + 2), _int(S, box + 3),
                                    _int(S, box + 4), _int(S, box + 5))
    best = -1.0
    best_flat = 0
    active = 0
    for i0 in range(wb0):
        g0 = _wrap(sb0 + i0, nx)
        for i1 in range(wb1):
            g1 = _wrap(sb1 + i1, ny)
            for i2 in range(wb2):
                g = (g0 * ny + g1) * nt + _wrap(sb2 + i2, nt)
                v = S[P0 + g]
                if v > 0:
                    active += 1
                if v > best or (v == best and g < best_flat):
                    best = v
                    best_flat = g
    S[st + S_ACTIVE] = active
    px = best_flat // (ny * nt)
    py = (best_flat // nt) % ny
    pt = best_flat % nt
    win = _int(S, H_WIN)
    axis = _int(S, H_FAXIS)
    sx, cx, sy, cy, s_t, c_t = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    for dx in range(-win, win + 1):
        x = _wrap(px + dx, nx)
        for dy in range(-win, win + 1):
            y = _wrap(py + dy, ny)
            for dt in range(-win, win + 1):
                t = _wrap(pt + dt, nt)
                v = S[P0 + (x * ny + y) * nt + t]
                sx += v * S[axis + nmax + x]
                cx += v * S[axis + x]
                sy += v * S[axis + 3 * nmax + y]
                cy += v * S[axis + 2 * nmax + y]
                s_t += v * S[axis + 5 * nmax + t]
                c_t += v * S[axis + 4 * nmax + t]
    two_pi = 2.0 * np.pi
    grid = ti.Vector([ti.atan2(sx, cx) * nx / two_pi, ti.atan2(sy, cy) * ny / two_pi,
                      ti.atan2(s_t, c_t) * nt / two_pi])
    for a in ti.static(range(3)):
        n = _int(S, H_NX + a)
        centre = (grid[a] + S[par + P_OX + a]) % n
        if centre >= n:  # a tiny negative value rounds to n
            centre = 0.0
        S[par + P_CX + a] = centre
        S[st + S_SEEDX + a] = ti.cast(ti.floor(grid[a] + 0.5), ti.i32) % n


@ti.kernel
def posecell_step(S: F64, ke: ti.template(), ki: ti.template()):
    """One pose-cell step in place (parameters and outputs in the slots of S; see the module doc).

    Each phase is one serial task (a `for _ in range(1)` block): LLVM optimises these small tasks far
    better than one large one, and serial tasks make the result independent of the thread count.
    `serialize=True` runs each task in the calling thread: without it every task goes through the
    thread pool, ~4 us each on a 2-core machine (more under load) for work that is serial anyway.
    """
    ti.loop_config(serialize=True)
    for _ in range(1):
        _inject(S)
        _box_from_occupancy(S)
        _frames_and_tables(S)
        _load_box(S)
    ti.loop_config(serialize=True)
    for _ in range(1):
        _excite_inhibit(S, ke, ki)
        _plan_motion(S)
    ti.loop_config(serialize=True)
    for _ in range(1):
        _path_integrate(S)
        _box_from_occupancy(S)
        _centre(S)


def _kernel_sizes(S: np.ndarray) -> tuple[int, int]:
    """(exc_size, inh_size) from the header of S: the kernel's compile-time arguments."""
    return int(S[H_KE]), int(S[H_KI])


def run_step(S: np.ndarray) -> None:
    """One step through Taichi's ordinary kernel call."""
    posecell_step(S, *_kernel_sizes(S))


def launcher(S: np.ndarray):
    """A no-argument callable that runs `run_step(S)` (S must stay alive and in place; it does here, the
    pose-cell object owns it). It reuses one launch context instead of redoing Taichi's per-call argument
    handling; on a Taichi whose internals differ it is `run_step` itself."""
    try:
        from taichi.lang import impl

        primal = posecell_step._primal
        key = primal.ensure_compiled(S, *_kernel_sizes(S))
        t_kernel = primal.compiled_kernels[key]
        context = t_kernel.make_launch_context()
        context.set_arg_external_array_with_shape((0,), int(S.ctypes.data), S.nbytes, S.shape, 0)
        prog = impl.get_runtime().prog
        compiled = prog.compile_kernel(prog.config(), prog.get_device_caps(), t_kernel)
        launch = prog.launch_kernel
    except (AttributeError, KeyError, TypeError, ImportError):
        return functools.partial(run_step, S)

    def step():
        launch(compiled, context)

    step.array = S  # keeps the array the context points at alive as long as the callable
    return step
