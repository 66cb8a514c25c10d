import warnings

import numpy as np
import pytest

import model.dae as dae
from controllers.closed_loop import ClosedLoop
from model.dae import IntegratorOptions
from model.scenarios import LoopSettings, get_scenario


def test_jit_and_interpreted_runs_agree(loops):
    a = loops["bsmc"].run(scenario=2)
    b = ClosedLoop("bsmc", LoopSettings(options=IntegratorOptions(reltol=1e-6, abstol=1e-8, max_num_steps=200_000,
                                                                jit=False)))
    rb = b.run(scenario=2)
    np.testing.assert_allclose(a.ise, rb.ise, rtol=1e-8)


def test_falls_back_without_a_compiler_and_says_so_once(monkeypatch, capfd):
    monkeypatch.setattr(dae, "c_compiler_available", lambda: False)
    monkeypatch.setattr(dae, "_WARNED", set())
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        loop = ClosedLoop("pd")
        r = loop.run(scenario=1, duration=0.5)
        assert np.isfinite(r.cost())
        ClosedLoop("bsp").run(scenario=1, duration=0.5)
    jit = [w for w in seen if issubclass(w.category, dae.JitWarning)]
    assert len(jit) == 1 and "no C compiler" in str(jit[0].message)  # once per process, not per build
    assert "4.5x slower" in str(jit[0].message)
    assert capfd.readouterr().err == ""  # a library warning, not a print
    assert "JIT off (no C compiler)" in dae.jit_status()


def test_falls_back_when_compilation_fails_and_says_so(monkeypatch, tmp_path):
    monkeypatch.setattr(dae, "JIT_CACHE_SCRIPT", tmp_path / "missing.py")  # the compiler command fails
    monkeypatch.setattr(dae, "_WARNED", set())
    loop = ClosedLoop("pd")
    with pytest.warns(dae.JitWarning, match="JIT compilation"):
        assert np.isfinite(loop.run(scenario=1, duration=0.5).cost())
    assert "fell back" in dae.jit_status()


def test_parallel_workers_write_nothing_into_the_working_directory(tmp_path, cli_env):
    """CasADi puts an integrator's generated jit_tmp.c into the current directory unless the build runs in
    the JIT folder; two workers started in one empty folder must leave it empty. CasADi writes the source
    whether or not the object file then comes from the cache, so the tests' warm cache serves here (the one
    cold compile is test_cache_serves_a_second_build's)."""
    import subprocess
    import sys

    work, out = tmp_path / "work", tmp_path / "out"
    work.mkdir()
    out.mkdir()
    r = subprocess.run([sys.executable, "-m", "tuning.search", "--scenario", "1", "--controller", "pd", "--trials", "6",
                        "--workers", "2", "--seed", "1", "--storage", f"journal:{out / 'j.log'}",
                        "--export", str(out / "g.yaml"), "--no-summary"], capture_output=True, text=True, env=cli_env,
                       cwd=work, timeout=300)
    assert r.returncode == 0, r.stderr
    assert list(work.iterdir()) == []
    assert "interpreted" not in r.stderr, r.stderr  # compiled (or from the cache), no fallback


def test_cache_serves_a_second_build(tmp_path, monkeypatch):
    monkeypatch.setenv("DELTA_JIT_CACHE", str(tmp_path))
    ClosedLoop("bsp").integrator(1.0)
    objs = list(tmp_path.glob("*.o"))
    assert len(objs) == 1
    mtime = objs[0].stat().st_mtime_ns
    loop = ClosedLoop("bsp")
    loop.integrator(1.0)
    assert objs[0].stat().st_mtime_ns == mtime and len(list(tmp_path.glob("*.o"))) == 1
    assert np.isfinite(loop.run(scenario=1, duration=1.0).cost())


@pytest.mark.skipif(not dae.c_compiler_available(), reason="no C compiler: no JIT build, nothing to watch")
def test_a_jit_build_leaves_every_threads_working_folder_alone(tmp_path, monkeypatch):
    """CasADi writes an integrator's C source (and its derivative integrators') into the working folder: the build
    runs where that is its own folder, so another thread of the caller never sees the working folder change, and
    nothing lands in it."""
    import os
    import threading

    import casadi as ca

    monkeypatch.chdir(tmp_path)
    seen: set[str] = set()
    done = threading.Event()

    def watch() -> None:
        while not done.is_set():
            seen.add(os.getcwd())

    watcher = threading.Thread(target=watch)
    watcher.start()
    try:
        loop = ClosedLoop("ctc")
        F = loop.integrator(0.37)  # a horizon no other test builds: a new integrator, its source written
        p = ca.MX.sym("p", loop.layout.size)
        x0 = loop.initial_state("home", loop.parameters(loop.gains_cls(), get_scenario(1)))[0]
        dae.in_scratch(lambda: ca.Function("g", [p], [ca.jacobian(F(x0=x0, p=p)["qf"][0], p)]))
    finally:
        done.set()
        watcher.join()
    assert seen == {str(tmp_path)}
    assert list(tmp_path.iterdir()) == []
    assert os.getcwd() == str(tmp_path)


def test_where_a_thread_cannot_have_its_own_folder_builds_take_turns_and_say_so(tmp_path, monkeypatch):
    """Without unshare(CLONE_FS) (another system, a container that refuses it) the process changes folder for a
    build: one build at a time, so two threads' builds never write into each other's folder; said once."""
    import os
    import threading

    monkeypatch.setattr(dae, "_own_cwd", lambda: False)
    monkeypatch.setattr(dae, "_WARNED", set())
    monkeypatch.chdir(tmp_path)
    folders = {k: tmp_path / k for k in "ab"}
    for f in folders.values():
        f.mkdir()
    started = {k: threading.Event() for k in "ab"}
    seen: dict[str, list[str]] = {}

    def build(k: str) -> str:
        other = "b" if k == "a" else "a"
        seen[k] = [os.getcwd()]
        started[k].set()
        started[other].wait(0.5)  # overlaps the other's build, unless the other must wait its turn
        seen[k].append(os.getcwd())
        return k

    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always")
        threads = [threading.Thread(target=dae.in_folder, args=(folders[k], build, k)) for k in "ab"]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    assert seen == {k: [str(folders[k])] * 2 for k in "ab"}
    assert sum(issubclass(w.category, dae.JitWarning) for w in said) == 1
    assert os.getcwd() == str(tmp_path)
