"""Sweeps on Dask (docs/contract.md section 2.8, "Running on Dask"): an embedded LocalCluster,
a real scheduler with worker processes one of which is killed mid-run, and a scheduler that
is not there. The arrays must be those of the local, threaded run, byte for byte."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np
import pytest

from tests.helpers import EXAMPLES, run_vigen
from vigen.sweeper import sweep

PAPER = EXAMPLES / "paper_triangle.yaml"


def same_arrays(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> bool:
    return set(a) == set(b) and all(a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]) for k in a)


@pytest.mark.slow
def test_local_cluster_gives_the_local_arrays() -> None:
    opts: dict[str, Any] = dict(samples=3000, chunk=500, steps=500, q_spread=15.0, speed_tol=0.3, bound=2.0)
    local = sweep(PAPER, threads=2, **opts)
    dask = sweep(PAPER, workers=2, **opts)
    assert dask.summary["run"]["mode"] == "dask LocalCluster(2)"
    assert same_arrays(dask.arrays, local.arrays)
    assert len(set(local["outcome"].tolist())) >= 3
    # a varied parameter (one run at a time, a per-run init) travels with the tasks as well
    opts |= {"samples": 1200, "vary": ["w=0.5:2"]}
    assert same_arrays(sweep(PAPER, workers=2, **opts).arrays, sweep(PAPER, threads=2, **opts).arrays)


class Cluster:
    """A ``dask scheduler`` and ``dask worker`` processes, each in its own process group
    (a worker is a nanny and its worker process: killing the group loses both at once)."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.procs: list[subprocess.Popen[bytes]] = []
        self.logs: list[IO[bytes]] = []
        self.address = ""

    def _start(self, *args: str) -> subprocess.Popen[bytes]:
        log = open(self.folder / f"{args[0]}-{len(self.procs)}.log", "wb")
        self.logs.append(log)
        proc = subprocess.Popen([sys.executable, "-m", "dask", *args], stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)
        self.procs.append(proc)
        return proc

    def start_scheduler(self) -> None:
        info = self.folder / "scheduler.json"
        proc = self._start("scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                           "--scheduler-file", str(info))
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            assert proc.poll() is None, "the scheduler exited"
            if info.exists():
                try:
                    self.address = json.loads(info.read_text(encoding="utf-8"))["address"]
                    return
                except (ValueError, KeyError):
                    pass
            time.sleep(0.1)
        raise AssertionError("no scheduler file within 60 s")

    def start_worker(self) -> subprocess.Popen[bytes]:
        return self._start("worker", self.address, "--nworkers", "1", "--nthreads", "1", "--no-dashboard")

    def wait_for_workers(self, count: int) -> None:
        from distributed import Client

        with Client(self.address, timeout="30s") as client:
            client.wait_for_workers(count, timeout=90)

    @staticmethod
    def kill(proc: subprocess.Popen[bytes]) -> None:
        if proc.poll() is None:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        proc.wait(timeout=30)

    def close(self) -> None:
        for proc in reversed(self.procs):
            try:
                self.kill(proc)
            except subprocess.TimeoutExpired:
                pass
        for log in self.logs:
            log.close()


@pytest.fixture()
def cluster(tmp_path: Path) -> Iterator[Cluster]:
    folder = tmp_path / "cluster"
    folder.mkdir()
    c = Cluster(folder)
    try:
        c.start_scheduler()
        yield c
    finally:
        c.close()


@pytest.mark.slow
def test_a_scheduler_that_loses_a_worker_gives_the_local_arrays(cluster: Cluster, tmp_path: Path) -> None:
    workers = [cluster.start_worker(), cluster.start_worker()]
    cluster.wait_for_workers(2)
    out = tmp_path / "out"
    args = ["sweep", str(PAPER), "-o", str(out), "--samples", "600000", "--chunk", "20000", "--steps", "4000",
            "--no-early-exit", "--no-pictures", "--quiet", "--scheduler", cluster.address]
    run = subprocess.Popen([sys.executable, "-m", "vigen.cli", *args], stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    try:
        work = out / ".paper_triangle.sweep"
        deadline = time.monotonic() + 300
        while run.poll() is None and time.monotonic() < deadline:
            if work.is_dir() and len(list(work.glob("chunk_*.npz"))) >= 2:
                break
            time.sleep(0.05)
        assert run.poll() is None, "the sweep ended before a worker could be lost"
        done_before = len(list(work.glob("chunk_*.npz")))
        assert done_before < 30
        Cluster.kill(workers[0])
        cluster.start_worker()
        _, err = run.communicate(timeout=600)
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
    assert run.returncode == 0, err
    log = (cluster.folder / "scheduler-0.log").read_text(encoding="utf-8", errors="replace")
    assert "Remove worker" in log  # the scheduler did lose one
    summary = json.loads((out / "paper_triangle" / "sweep.json").read_text(encoding="utf-8"))
    assert summary["run"]["mode"] == f"dask {cluster.address}" and summary["samples"] == 600000
    local = sweep(PAPER, samples=600000, chunk=20000, steps=4000, early_exit=False, threads=2)
    with np.load(out / "paper_triangle" / "sweep.npz") as z:
        assert same_arrays({k: z[k] for k in z.files}, local.arrays)
    assert not work.exists()


@pytest.mark.slow
def test_no_scheduler_there_is_exit_2(tmp_path: Path) -> None:
    # A hang would be the subprocess timeout (a failure), not a slow pass: no clock is asserted.
    proc = run_vigen("sweep", str(PAPER), "-o", str(tmp_path / "out"), "--samples", "100", "--steps", "50",
                     "--quiet", "--scheduler", "tcp://127.0.0.1:1", timeout=180)
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert "tcp://127.0.0.1:1" in lines[0] and "cannot connect" in lines[0], proc.stderr
    assert not (tmp_path / "out" / "paper_triangle").exists()
