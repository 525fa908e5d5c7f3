"""The one runner: job store (resume after kill -9, Ctrl-C), lock, early --out check, job keys,
parallel and Dask executors giving the same table, the overrun watchdog, sweeps from TOML."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from ckboo.cli import compare
from ckboo.core.instance import Instance
from ckboo.core.stop import Stop
from ckboo.data.generator import GeneratorConfig, random_instance, write_set
from ckboo.runner.executors import ProcessExecutor
from ckboo.runner.run import LoadedInstance, SolverSpec, make_jobs, solve_all
from ckboo.runner.store import OutputDirError, RunLock
from tests.conftest import REPO, assert_table1_recomputable

COLS = ["instance", "method", "objective", "arm_distance_mm", "sequence", "status"]


@pytest.fixture(scope="module")
def inst_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("inst")
    write_set("validation", d, GeneratorConfig(n_beam_nodes=40, n_beams=10), size=6)
    return d


def _table(out: Path) -> pd.DataFrame:
    df = pd.read_csv(out / "table1.csv", keep_default_na=False, na_values=[""])
    return df[COLS].sort_values(["instance", "method"]).reset_index(drop=True)


def _cli(args: list[str], **kw) -> subprocess.Popen:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([sys.executable, "compare.py", *args, "--no-progress"], cwd=REPO,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def _wait_for_jobs(out: Path, n: int, proc: subprocess.Popen, timeout: float = 120) -> int:
    t0 = time.time()
    while time.time() - t0 < timeout:
        done = len(list((out / "jobs").glob("*.json"))) if (out / "jobs").is_dir() else 0
        if done >= n:
            return done
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    raise AssertionError(f"fewer than {n} jobs stored after {timeout} s")


def test_kill_9_then_resume_recomputes_nothing_finished(inst_dir, tmp_path):
    args = ["--instances", str(inst_dir), "--solvers", "ils,heuristic", "--no-fmo"]
    ref = tmp_path / "ref"
    assert compare([*args, "--out", str(ref), "--no-progress"]) == 0
    out = tmp_path / "crashed"
    proc = _cli([*args, "--out", str(out)])
    _wait_for_jobs(out, 3, proc)
    proc.kill()  # SIGKILL: no cleanup of any kind
    proc.wait()
    stored = len(list((out / "jobs").glob("*.json")))
    # a write the kill cut short may leave its .tmp (nothing survives SIGKILL to remove it), but
    # never a partial .json: every stored job reads back whole
    assert 3 <= stored < 12
    assert all(json.loads(f.read_text())["status"] == "feasible" for f in (out / "jobs").glob("*.json"))
    done = subprocess.run([sys.executable, "compare.py", *args, "--out", str(out), "--no-progress"],
                          cwd=REPO, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert not list((out / "jobs").glob(".*.tmp"))  # the resumed run removed any it found
    assert f"{12 - stored} jobs solved, {stored} read back" in done.stdout
    pd.testing.assert_frame_equal(_table(out), _table(ref))
    assert_table1_recomputable(pd.read_csv(out / "table1.csv", keep_default_na=False, na_values=[""]))


def test_ctrl_c_keeps_finished_jobs_and_exits_130(inst_dir, tmp_path):
    out = tmp_path / "res"
    proc = _cli(["--instances", str(inst_dir), "--solvers", "ils", "--no-fmo", "--out", str(out)])
    _wait_for_jobs(out, 1, proc)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert "interrupted" in stderr and "run the same command again to resume" in stderr
    assert "Traceback" not in stderr
    kept = list((out / "jobs").glob("*.json"))
    assert 1 <= len(kept) < 6
    for f in kept:  # every stored job is a whole, readable result
        rec = json.loads(f.read_text())
        assert rec["status"] == "feasible" and len(rec["sequence"]) == 10
    assert not (out / ".ckboo.lock").exists()


def test_ctrl_c_in_cpsat_is_not_stored_as_a_result(tmp_path):
    inst = tmp_path / "big.json"
    from ckboo.core.instance import save_instance

    save_instance(random_instance(5, GeneratorConfig(n_beam_nodes=100, n_beams=25)), inst)
    out = tmp_path / "res"
    proc = _cli(["--instances", str(inst), "--solvers", "cpsat", "--no-fmo", "--out", str(out),
                 "--exact-time-limit", "120"])
    time.sleep(8)  # inside the CP-SAT search (after the ILS warm start)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert not list((out / "jobs").glob("*.json"))
    assert not (out / "table1.csv").exists()


def test_lock_and_early_out_checks(inst_dir, tmp_path, capsys):
    out = tmp_path / "res"
    out.mkdir()
    with RunLock(out):
        with pytest.raises(OutputDirError, match="another run is writing there"):
            RunLock(out).acquire()
        assert compare(["--instances", str(inst_dir), "--solvers", "heuristic", "--out", str(out),
                     "--no-progress"]) == 2
        assert "another run is writing there" in capsys.readouterr().err
    assert not list(out.iterdir())  # nothing solved, nothing written
    afile = tmp_path / "file.txt"
    afile.write_text("x")
    for bad, msg in ((afile, "exists and is not a directory"), (afile / "sub", "cannot write there")):
        t0 = time.perf_counter()
        assert compare(["--instances", str(inst_dir), "--out", str(bad), "--no-progress"]) == 2
        assert msg in capsys.readouterr().err and time.perf_counter() - t0 < 5


def test_job_key_follows_content_not_location(inst_dir, tmp_path):
    inst = Instance.from_dict(json.loads(next(inst_dir.glob("*.json")).read_text()))
    items = [LoadedInstance(Path("a.json"), inst), LoadedInstance(Path("b/c.json"), inst)]
    a, b = make_jobs(items, [SolverSpec("ils")], [0])
    assert a.key == b.key
    keys = {a.key}
    for spec, seed, other in ((SolverSpec("ils", stops=(Stop(max_stall=5),)), 0, inst),
                              (SolverSpec("ils"), 1, inst),
                              (SolverSpec("heuristic", params={"n_nearest": 3}), 0, inst),
                              (SolverSpec("ils"), 0, inst.with_changes(spread_K=0.003))):
        (job,) = make_jobs([LoadedInstance(Path("a.json"), other)], [spec], [seed])
        keys.add(job.key)
    assert len(keys) == 5


def test_parallel_workers_give_the_serial_table(inst_dir, tmp_path):
    args = ["--instances", str(inst_dir), "--solvers", "ils,dqn-search,heuristic,random", "--no-fmo",
            "--no-progress"]
    assert compare([*args, "--out", str(tmp_path / "one")]) == 0
    assert compare([*args, "--out", str(tmp_path / "two"), "--workers", "2"]) == 0
    pd.testing.assert_frame_equal(_table(tmp_path / "one"), _table(tmp_path / "two"))


def test_threads_per_job_is_set_and_recorded(inst_dir, tmp_path, monkeypatch):
    """--threads reaches every job (a timing study beside other work sets it) and run.json says
    what the jobs had; without it a serial run's jobs get every core."""
    import ckboo.runner.executors as executors
    from ckboo.core.threads import cores

    seen: list[int | None] = []
    real_execute = executors.execute

    def recording_execute(job, threads=None):
        seen.append(threads)
        return real_execute(job, threads)

    monkeypatch.setattr(executors, "execute", recording_execute)
    args = ["--instances", str(inst_dir), "--solvers", "heuristic", "--no-fmo", "--no-progress"]
    assert compare([*args, "--out", str(tmp_path / "one"), "--threads", "1"]) == 0
    assert seen and set(seen) == {1}
    info = json.loads((tmp_path / "one" / "run.json").read_text())
    assert info["execution"]["threads_per_job"] == 1
    assert compare([*args, "--out", str(tmp_path / "all")]) == 0
    info = json.loads((tmp_path / "all" / "run.json").read_text())
    assert info["execution"]["threads_per_job"] == cores()


@pytest.fixture
def misbehaving(monkeypatch):
    """'sleepy' and 'crasher' registered here and, through CKBOO_PLUGINS, in spawned workers;
    unregistered afterwards (a run of all solvers elsewhere must not meet them)."""
    from ckboo.core import registry
    from tests.plugins import misbehaving as mb

    for cls in (mb.IgnoresItsLimit, mb.DiesHard):
        registry._REGISTRY.pop(cls.name, None)
        monkeypatch.setitem(registry._REGISTRY, cls.name, cls)
    monkeypatch.setenv("CKBOO_PLUGINS", "tests.plugins.misbehaving")
    monkeypatch.setenv("CKBOO_SLEEPY_S", "30")


def test_watchdog_records_timeouts_and_dead_workers(inst_dir, misbehaving):
    insts = [Instance.from_dict(json.loads(p.read_text())) for p in sorted(inst_dir.glob("*.json"))[:2]]
    specs = [SolverSpec("sleepy", stops=(Stop(time_limit_s=0.5),)),
             SolverSpec("crasher"), SolverSpec("heuristic")]
    t0 = time.perf_counter()
    res = solve_all(insts, specs, executor=ProcessExecutor(2, grace_s=1.0))
    assert time.perf_counter() - t0 < 25
    errors = {j.method: res.outcomes[j.key].error for j in res.jobs}
    assert errors["sleepy"].startswith("timeout: no result after")
    assert errors["crasher"] == "worker died (exit code 3)"
    assert all(s.status == "feasible" for s in res.solutions("heuristic"))  # the sweep went on


def test_sweep_config_runs_and_rejects_bad_fields(inst_dir, tmp_path, capsys):
    cfg = tmp_path / "sweep.toml"
    cfg.write_text(f'instances = ["{inst_dir}"]\nseeds = [0, 1]\n'
                   '[[solvers]]\nname = "ils"\nstops = [{max_stall = 5}, {max_stall = 20}]\n'
                   '[[solvers]]\nname = "heuristic"\nparams = {n_nearest = 3}\nlabel = "h3"\n')
    out = tmp_path / "res"
    assert compare(["--config", str(cfg), "--out", str(out), "--no-progress"]) == 0
    df = pd.read_csv(out / "table1.csv", keep_default_na=False, na_values=[""])
    assert len(df) == 6 * 2 * 3 and set(df["seed"]) == {0, 1}
    assert set(df["method"]) == {"ils [stall 5]", "ils [stall 20]", "h3"}
    assert_table1_recomputable(df)
    info = json.loads((out / "run.json").read_text())
    assert info["budgets"]["h3"]["params"] == {"n_nearest": "3"}
    assert info["budgets"]["ils [stall 5]"]["kind"] == "work"
    for body, msg in (('[[solvers]]\nname = "ils"\nparams = {max_kicks = 3}\n', "unknown parameter"),
                      ('[[solvers]]\nname = "ils"\nstops = [{max_stall = -1}]\n', "max_stall"),
                      ('seeds = [-1]\n[[solvers]]\nname = "ils"\n', "'seeds'"),
                      ('[[solvers]]\nname = "gurobi"\n', "unknown solver"),
                      ('solver = 1\n', "unknown key")):
        cfg.write_text(body)
        assert compare(["--config", str(cfg), "--out", str(out), "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert str(cfg) in err and msg in err, err


@pytest.mark.slow
def test_dask_cluster_gives_the_local_table(inst_dir, tmp_path):
    """A real scheduler and two real workers on 127.0.0.1, no mocks."""
    from ckboo.runner.dask_local import local_dask_cluster

    args = ["--instances", str(inst_dir), "--solvers", "ils,dqn,heuristic", "--no-fmo",
            "--no-progress"]
    with local_dask_cluster(2) as address:
        assert compare([*args, "--out", str(tmp_path / "local"), "--workers", "2"]) == 0
        assert compare([*args, "--out", str(tmp_path / "dask"), "--scheduler", address]) == 0
    pd.testing.assert_frame_equal(_table(tmp_path / "local"), _table(tmp_path / "dask"))
    info = json.loads((tmp_path / "dask" / "run.json").read_text())
    assert info["execution"]["executor"] == "dask" and info["execution"]["workers"] == 2


def test_default_budgets_give_the_same_results_under_cpu_load(inst_dir, tmp_path):
    """Work budgets, not wall clocks: a busy-loop process beside the run changes no objective
    and no sequence of any solver."""
    files = ",".join(str(p) for p in sorted(inst_dir.glob("*.json"))[:2])
    args = ["--instances", files, "--no-fmo", "--no-progress",
            "--solvers", "heuristic,random,ils,dqn,dqn-search,heuristic-ls,cpsat,clinical"]
    assert compare([*args, "--out", str(tmp_path / "idle")]) == 0
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        assert compare([*args, "--out", str(tmp_path / "busy")]) == 0
    finally:
        for h in hogs:
            h.kill()
    pd.testing.assert_frame_equal(_table(tmp_path / "idle"), _table(tmp_path / "busy"))


def test_resume_removes_half_done_writes_and_keeps_the_jobs(tmp_path):
    from ckboo.runner.store import JobStore

    jobs = tmp_path / "jobs"
    jobs.mkdir()
    (jobs / "0a1b.json").write_text("{}\n")
    (jobs / ".0a1b.json.x7k2q9.tmp").write_text('{"key": "0a')  # a write cut short by kill -9
    (jobs / ".other-file.tmp").write_text("not the store's")
    assert JobStore(tmp_path).remove_partial_writes() == 1
    assert sorted(p.name for p in jobs.iterdir()) == [".other-file.tmp", "0a1b.json"]
    assert JobStore(tmp_path / "absent").remove_partial_writes() == 0


def test_a_stored_job_reads_back_its_peak_memory(tmp_path):
    from ckboo.runner.jobs import execute
    from ckboo.runner.run import LoadedInstance, SolverSpec, make_jobs
    from ckboo.runner.store import JobStore

    inst = random_instance(4, GeneratorConfig(n_beam_nodes=12, n_beams=4))
    job = make_jobs([LoadedInstance(tmp_path / "i.json", inst)], [SolverSpec("heuristic")], [0])[0]
    out = execute(job)
    assert out.peak_rss_mb > 0
    store = JobStore(tmp_path)
    store.save(job, out)
    assert store.load(job).peak_rss_mb == out.peak_rss_mb
    rec = json.loads(store.path(job).read_text())
    del rec["peak_rss_mb"]  # a record written before the field existed
    store.path(job).write_text(json.dumps(rec))
    assert math.isnan(store.load(job).peak_rss_mb)


def test_a_fresh_worker_reports_its_own_peak_memory_not_its_parents(tmp_path):
    """A worker spawned by a process holding 400 MB measures its own peak, not the parent's."""
    from ckboo.runner.bench import fresh_process_executor
    from ckboo.runner.run import LoadedInstance, SolverSpec, make_jobs, run_jobs

    ballast = bytearray(400 * 2**20)  # the parent's resident memory at the spawn
    ballast[::4096] = b"x" * len(ballast[::4096])
    inst = random_instance(4, GeneratorConfig(n_beam_nodes=12, n_beams=4))
    jobs = make_jobs([LoadedInstance(tmp_path / "i.json", inst)], [SolverSpec("heuristic")], [0])
    res = run_jobs(jobs, None, executor=fresh_process_executor(1), progress=False)
    (_, out), = res.pairs()
    assert 0 < out.peak_rss_mb < 350, out.peak_rss_mb
    del ballast
