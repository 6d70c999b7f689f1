"""Figures of a synthetic session that show at a glance whether it looks like a real one (matplotlib, Agg).

`plot_session(session, out_dir)` writes trajectory.png (LED track, forced and choice runs, pause sites; along a
recorded path, synth.recorded: running and tracking gaps),
lfp_traces.png (3 s of the first channel of each region, running and still around the largest ripple),
spectra.png (Welch PSD by region), rate_maps.png (the busiest place cells while running, by linear position)
and theta_vs_speed.png (6-10 Hz power of the first HPC channel in 1 s windows against speed).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from brainslam_ti.recording.session import Session

from .recorded import GAP, RUN


def _trajectory_figure(plt, session: Session, lfp: np.ndarray):
    """The raw LED track and the true path by epoch on the maze skeleton."""
    tr, fs, maze = session.truth, session.fs, session.maze
    speed, epoch, pos = np.asarray(tr["speed"]), np.asarray(tr["epoch"]), np.asarray(tr["pos"])
    fig, axes = plt.subplots(1, 3, figsize=(12, 5.5))
    step = max(int(fs / 25), 1)
    xy = session.tracking.xy
    runs = ((("running (recorded path)", RUN, "tab:blue"), ("tracking gaps (rests at the last row)", GAP, "tab:red"))
            if "trajectory" in session.attrs else (("forced runs", 1, "tab:blue"), ("choice runs", 2, "tab:orange")))
    panels = (("LED (raw, 25 Hz)", None, "0.4"), *runs)
    for ax, (title, code, colour) in zip(axes, panels):
        for a, b in maze.edges:
            ax.plot(*maze.nodes[[a, b]].T, color="0.85", lw=6, zorder=0)
        if code is None:
            ax.plot(xy[:, 0], xy[:, 1], ".", color=colour, ms=1)
        else:
            sel = np.flatnonzero(epoch[::step] == code) * step
            ax.plot(pos[sel, 0], pos[sel, 1], ".", ms=2, color=colour)
            still = np.flatnonzero((epoch[::step] == 0) & (speed[::step] == 0)) * step
            ax.plot(pos[still, 0], pos[still, 1], "o", ms=8, mfc="none", color="tab:gray", label="pause sites")
            ax.legend(loc="upper right", fontsize=7)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_title(title)
    axes[0].set_ylabel("y (m)")
    return fig


def _traces_figure(plt, session: Session, lfp: np.ndarray):
    """Three seconds of LFP per region, running and still (centred on the largest ripple)."""
    tr, fs = session.truth, session.fs
    speed = np.asarray(tr["speed"])
    regions = list(dict.fromkeys(session.regions))
    first = {r: session.regions.index(r) for r in regions}
    span = int(3 * fs)
    n_win = max(len(speed) // span, 1)
    windows = speed[: n_win * span].reshape(n_win, -1)
    still = int(np.argmin(windows.max(axis=1))) * span
    ripple_t = np.asarray(tr["ripple_t_s"])
    if len(ripple_t):  # centre the still window on the largest ripple
        biggest = ripple_t[np.argmax(np.asarray(tr["ripple_amp_rel"]))]
        still = int(np.clip((biggest - 1.5) * fs, 0, max(len(lfp) - span, 0)))
    picks = ((int(np.argmax(windows.min(axis=1))) * span, "running"), (still, "still (largest ripple centred)"))
    fig, axes = plt.subplots(len(regions), 2, figsize=(11, 2.2 * len(regions)), squeeze=False)
    for row, r in enumerate(regions):
        ch = first[r]
        for col, (a, label) in enumerate(picks):
            ax = axes[row, col]
            t = np.arange(a, min(a + span, len(lfp))) / fs
            ax.plot(t, lfp[a : a + len(t), ch], lw=0.5)
            ax.set_title(f"{session.channel_names[ch]} ({r}), {label}", fontsize=9)
            ax.set_ylabel("uV")
    axes[-1, 0].set_xlabel("time (s)")
    axes[-1, 1].set_xlabel("time (s)")
    return fig


def _spectra_figure(plt, session: Session, lfp: np.ndarray):
    """Welch power spectra averaged over each region's channels."""
    from scipy.signal import welch

    fs = session.fs
    regions = list(dict.fromkeys(session.regions))
    fig, ax = plt.subplots(figsize=(6, 4))
    for r in regions:
        cols = [i for i, g in enumerate(session.regions) if g == r]
        f, p = welch(lfp[:, cols], fs=fs, nperseg=int(2 * fs), axis=0)
        keep = (f >= 0.5) & (f <= 600)
        ax.loglog(f[keep], p[keep].mean(axis=1), label=r)
    ax.set_xlabel("frequency (Hz)")
    ax.set_ylabel("PSD (uV^2/Hz)")
    ax.set_title("power spectra by region")
    ax.legend()
    return fig


def _rate_maps_figure(plt, session: Session, lfp: np.ndarray):
    """Rate maps along the track of the six most active place cells while running."""
    tr, fs, maze = session.truth, session.fs, session.maze
    speed = np.asarray(tr["speed"])
    linear = np.asarray(tr["linear"])
    cell = np.asarray(tr["spike_cell"])
    sample = np.asarray(tr["spike_sample"])
    kinds = np.asarray(tr["cell_kind"])
    place = np.flatnonzero(kinds == 0)
    moving = speed > 0.05
    bins = np.linspace(0, maze.length, 100)
    occupancy = np.histogram(linear[moving], bins)[0] / fs
    counts = np.bincount(cell[moving[sample]], minlength=len(kinds)) if len(cell) else np.zeros(len(kinds))
    show = place[np.argsort(-counts[place])][:6]
    fig, axes = plt.subplots(len(show) or 1, 1, figsize=(7, 1.2 * max(len(show), 1) + 0.6), squeeze=False)
    centres = 0.5 * (bins[1:] + bins[:-1])
    for ax, c in zip(axes[:, 0], show):
        s = sample[(cell == c) & moving[sample]]
        rate = np.histogram(linear[s], bins)[0] / np.maximum(occupancy, 1e-9)
        ax.fill_between(centres, rate, step="mid", alpha=0.7)
        ax.set_ylabel(f"cell {c}\nHz", fontsize=8)
    axes[-1, 0].set_xlabel("linear position (m)")
    axes[0, 0].set_title("place-cell rate maps while running")
    return fig


def _theta_figure(plt, session: Session, lfp: np.ndarray):
    """Theta (6-10 Hz) power against running speed on the first hpc channel."""
    from scipy.signal import butter, sosfiltfilt

    tr, fs = session.truth, session.fs
    speed = np.asarray(tr["speed"])
    regions = list(dict.fromkeys(session.regions))
    first = {r: session.regions.index(r) for r in regions}
    ch = first["hpc"]
    win = int(fs)
    n = len(lfp) // win
    theta = sosfiltfilt(butter(3, [6, 10], "bandpass", fs=fs, output="sos"), lfp[: n * win, ch])
    power = np.mean(theta.reshape(n, win) ** 2, axis=1)
    v = speed[: n * win].reshape(n, win).mean(axis=1)
    fig, ax = plt.subplots(figsize=(5, 4))
    ax.semilogy(100 * v, power, ".", ms=3)
    r = np.corrcoef(v, np.log(power))[0, 1]
    ax.set_xlabel("speed (cm/s)")
    ax.set_ylabel("6-10 Hz power (uV^2)")
    ax.set_title(f"theta power vs speed ({session.channel_names[ch]}), r = {r:.2f}")
    return fig

def plot_session(session: Session, out_dir: str | Path) -> list[Path]:
    """Write PNG figures that show at a glance whether the session looks like a real one; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    lfp = np.asarray(session.lfp)
    paths = []

    def save(fig, name):
        path = out_dir / name
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)

    save(_trajectory_figure(plt, session, lfp), "trajectory.png")
    save(_traces_figure(plt, session, lfp), "lfp_traces.png")
    save(_spectra_figure(plt, session, lfp), "spectra.png")
    save(_rate_maps_figure(plt, session, lfp), "rate_maps.png")
    if "hpc" in session.regions:
        save(_theta_figure(plt, session, lfp), "theta_vs_speed.png")
    return paths
