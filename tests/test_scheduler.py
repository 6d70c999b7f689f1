"""Usable CPUs, the scheduler interface, and the stress bench on a 2-worker Dask LocalCluster (resume after a
worker is killed mid-run)."""

import csv
import os
import signal
import threading
import time

import pytest

from brainslam_ti.runtime.cpus import cgroup_quota, own_cgroups, usable_cpus
from brainslam_ti.runtime.scheduler import SchedulerError, check_spec, open_scheduler
from brainslam_ti.decoders.oracle import oracle_decodes
from brainslam_ti.benches.stress import parse_grid, run_cell, run_stress
from lap_session import lap_session


def _fake_fs(root, proc_cgroup, files):
    """A filesystem root holding proc/self/cgroup and the given files under sys/fs/cgroup."""
    (root / "proc" / "self").mkdir(parents=True)
    (root / "proc" / "self" / "cgroup").write_text(proc_cgroup)
    for name, text in files.items():
        path = root / "sys" / "fs" / "cgroup" / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return root


def test_cgroup_v2_quota_is_the_smallest_from_the_own_cgroup_up_to_the_root(tmp_path):
    own = "0::/slurm/job7/step0\n"
    root = _fake_fs(tmp_path / "a", own, {"cpu.max": "max 100000\n", "slurm/job7/cpu.max": "150000 100000\n",
                                         "slurm/job7/step0/cpu.max": "400000 100000\n"})
    assert own_cgroups(root) == ("/slurm/job7/step0", "/")
    assert cgroup_quota(root) == 1.5  # the job's limit caps its step's larger one
    assert usable_cpus(root) == min(len(os.sched_getaffinity(0)), 2)  # 1.5 CPUs round up to 2
    root = _fake_fs(tmp_path / "b", own, {"slurm/job7/step0/cpu.max": "50000 100000\n"})  # no file above
    assert cgroup_quota(root) == 0.5 and usable_cpus(root) == 1  # at least one
    root = _fake_fs(tmp_path / "c", own, {"cpu.max": "max 100000\n", "slurm/job7/cpu.max": "max 100000\n",
                                         "slurm/cpu.max": "not a quota\n"})
    assert cgroup_quota(root) is None and usable_cpus(root) == len(os.sched_getaffinity(0))
    root = _fake_fs(tmp_path / "d", "0::/\n", {"slurm/job7/cpu.max": "100000 100000\n"})  # another cgroup's
    assert cgroup_quota(root) is None


@pytest.mark.parametrize("mount", ["cpu,cpuacct", "cpu"])
def test_cgroup_v1_quota_of_the_cpu_controllers_cgroup(tmp_path, mount):
    own = "12:memory:/elsewhere\n4:cpu,cpuacct:/docker/abc\n0::/\n"
    files = {f"{mount}/docker/abc/cpu.cfs_quota_us": "-1\n", f"{mount}/docker/abc/cpu.cfs_period_us": "100000\n",
             f"{mount}/docker/cpu.cfs_quota_us": "250000\n", f"{mount}/docker/cpu.cfs_period_us": "100000\n",
             f"{mount}/elsewhere/cpu.cfs_quota_us": "10000\n", f"{mount}/elsewhere/cpu.cfs_period_us": "100000\n"}
    root = _fake_fs(tmp_path, own, files)
    assert own_cgroups(root) == ("/", "/docker/abc")
    assert cgroup_quota(root) == 2.5  # the parent's quota; -1 is no limit; the memory controller's path is not read
    (root / "sys/fs/cgroup" / mount / "docker/cpu.cfs_period_us").unlink()  # a quota without its period
    assert cgroup_quota(root) is None


def test_cgroup_quota_without_proc_or_cgroup_files(tmp_path):
    assert cgroup_quota(tmp_path / "absent") is None
    (tmp_path / "sys/fs/cgroup").mkdir(parents=True)
    (tmp_path / "sys/fs/cgroup/cpu.max").write_text("300000 100000\n")
    assert own_cgroups(tmp_path) == ("/", "/") and cgroup_quota(tmp_path) == 3.0  # no /proc: the root's quota
    (tmp_path / "proc/self").mkdir(parents=True)
    (tmp_path / "proc/self/cgroup").write_bytes(b"\xff\xfe garbage")
    assert cgroup_quota(tmp_path) == 3.0
    assert usable_cpus() >= 1  # the real machine's files


def test_usable_cpus_without_sched_getaffinity(tmp_path, monkeypatch):
    monkeypatch.delattr(os, "sched_getaffinity")  # macOS
    assert usable_cpus(tmp_path) == (os.cpu_count() or 1)


def _square_plus(x, offset):
    return x * x + offset


def _taichi_threads(**shared):
    from brainslam_ti.slam import _taichi  # noqa: F401  (initialises Taichi in this worker)
    import taichi as ti

    return ti.lang.impl.current_cfg().cpu_max_num_threads


def test_process_scheduler_shares_data_and_sets_taichi_threads():
    with open_scheduler("processes", workers=2, shared={"offset": 10}) as sched:
        assert sorted(sched.map(_square_plus, [(i,) for i in range(5)])) == [10, 11, 14, 19, 26]
        assert list(sched.map(_taichi_threads, [()])) == [max(1, usable_cpus() // 2)]


def test_unknown_scheduler_and_missing_cluster_are_named():
    with pytest.raises(SchedulerError, match="unknown scheduler 'threads'"):
        check_spec("threads")
    pytest.importorskip("distributed")
    with pytest.raises(SchedulerError, match="no Dask scheduler answers at tcp://127.0.0.1:9"):
        with open_scheduler("tcp://127.0.0.1:9", timeout_s=1):
            pass


GRID = """
repeats = 1
[baseline]
noise = "pos=0.03"
[[sweep]]
name = "noise"
pos_noise_m = [0.0, 0.1, 0.2]
relax = [true, false]
"""


def read(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def cluster():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as c:
        yield c


def test_dask_stress_rows_equal_in_process_runs_and_workers_get_threads(cluster, tmp_path):
    session = lap_session(minutes=0.5)
    decodes = oracle_decodes(session, 0.128)
    rows = run_stress(decodes, session.maze, tmp_path / "d", GRID, progress=False, scheduler=cluster.scheduler_address)
    cells, _ = parse_grid(GRID)
    assert sorted(r["key"] for r in rows) == sorted(c.key for c in cells)
    by_key = {r["key"]: r for r in rows}
    for cell in (cells[1], cells[-1]):  # the same numbers as the cell run here, in this process
        here = run_cell(cell, 0, decodes, session.maze)
        there = by_key[cell.key]
        for column in ("final_world_mae_cm", "erroneous_links", "precision", "rts_smoother_world_mae_cm"):
            assert float(there[column]) == pytest.approx(float(here[column]), rel=1e-9, abs=1e-12)
    # the worker plugin gave every Dask worker its Taichi thread setting (one per worker of an existing cluster)
    from distributed import Client

    with Client(cluster.scheduler_address) as client:
        assert set(client.run(_taichi_threads).values()) == {1}


def test_killed_dask_worker_loses_and_duplicates_no_row(cluster, tmp_path):
    from distributed import Client

    session = lap_session(minutes=0.5)
    decodes = oracle_decodes(session, 0.128)
    out = tmp_path / "kill"
    grid = GRID.replace("repeats = 1", "repeats = 4")
    error = []

    def bench():
        try:
            run_stress(decodes, session.maze, out, grid, progress=False, scheduler=cluster.scheduler_address)
        except Exception as exc:  # a lost task surfaces here; the rerun below must still complete the table
            error.append(exc)

    thread = threading.Thread(target=bench)
    thread.start()
    deadline = time.time() + 120
    while time.time() < deadline and (not (out / "results.csv").exists() or len(read(out / "results.csv")) < 3):
        time.sleep(0.05)
    with Client(cluster.scheduler_address) as client:
        pids = client.run(os.getpid)
    os.kill(next(iter(pids.values())), signal.SIGKILL)
    killed_at = len(read(out / "results.csv"))
    thread.join(timeout=300)
    assert 3 <= killed_at < 32  # mid-run
    assert not thread.is_alive()
    run_stress(decodes, session.maze, out, grid, progress=False, scheduler=cluster.scheduler_address)  # resume
    rows = read(out / "results.csv")
    assert len(rows) == 32 and len({(r["key"], r["repeat"]) for r in rows}) == 32
    print(f"killed a worker after {killed_at} of 32 rows; first pass error: {error}")


def test_the_process_pool_path_never_imports_dask():
    import subprocess
    import sys

    code = ("import sys\nfrom brainslam_ti import cli\nfrom brainslam_ti.benches import batch, stress, stress_search\n"
            "from brainslam_ti.runtime.scheduler import open_scheduler\n"
            "with open_scheduler('processes', workers=1) as s:\n    pass\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "TI_SKIP_VERSION_CHECK": "ON"})
    assert out.stdout.strip().splitlines()[-1] == "[]"
