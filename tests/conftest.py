"""Test-wide settings: one torch thread (the machine's cores are shared), a bounded hypothesis."""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest  # noqa: E402
import torch  # noqa: E402
from hypothesis import settings  # noqa: E402

torch.set_num_threads(1)

# CI (.ci/run sets CI=1): derandomized, so a run is reproducible; elsewhere hypothesis explores
settings.register_profile("ci", max_examples=60, deadline=None, derandomize=True)
settings.register_profile("dev", max_examples=100, deadline=None)
settings.load_profile("ci" if os.environ.get("CI") else "dev")


# ---- optional CPU accounting: SWARMGUARD_TEST_CPU_LOG=FILE writes one JSON line per test ------------------------
# (wall s, this process's CPU s, its children's CPU s): the suite's cost on an idle machine is the CPU column, which a
# loaded machine does not inflate the way it inflates wall time. Summarise with `python bench/suite_cost.py FILE`.
_CPU_LOG = os.environ.get("SWARMGUARD_TEST_CPU_LOG")

if _CPU_LOG:
    import json as _json
    import resource as _resource
    import time as _time

    import pytest as _pytest

    def _cpu() -> tuple[float, float]:
        s, c = _resource.getrusage(_resource.RUSAGE_SELF), _resource.getrusage(_resource.RUSAGE_CHILDREN)
        return s.ru_utime + s.ru_stime, c.ru_utime + c.ru_stime

    @_pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(item, nextitem):
        w0, (s0, c0) = _time.perf_counter(), _cpu()
        yield
        w1, (s1, c1) = _time.perf_counter(), _cpu()
        with open(_CPU_LOG, "a") as f:
            f.write(_json.dumps({"test": item.nodeid, "wall_s": round(w1 - w0, 3), "cpu_s": round(s1 - s0, 3),
                                 "children_cpu_s": round(c1 - c0, 3)}) + "\n")


def pytest_configure(config):
    """With xdist workers (the default ``-n auto``): compile numba's kernels and generate the MAVLink dialect once, in
    the controller, before the workers start -- on a fresh checkout each worker would otherwise compile the same kernels
    (~45 CPU-s each) at the same time."""
    if hasattr(config, "workerinput") or config.getoption("dist", "no") == "no" or not config.getoption("numprocesses", None):
        return
    import sys
    import time

    from sim.sitl import dialect

    dialect.load()
    from agents.consensus import kernels

    if kernels.available() and kernels.needs_compile():
        import subprocess

        t = time.perf_counter()
        print("conftest: compiling the numba kernels once for every worker ...", file=sys.stderr, flush=True)
        # two processes, one per core (numba compiles single-threaded; each kernel has its own cache entry)
        groups = (("geometric_median_np", "fuse_cycle"), tuple(n for n in kernels.WARMABLE if n not in ("geometric_median_np", "fuse_cycle")))
        code = "import sys; from agents.consensus import kernels; kernels.compile_kernels(sys.argv[1].split(','))"
        procs = [subprocess.Popen([sys.executable, "-c", code, ",".join(g)]) for g in groups]
        for p in procs:
            p.wait()
        print(f"conftest: compiled in {time.perf_counter() - t:.0f} s", file=sys.stderr, flush=True)


_DURATIONS = os.path.join(os.path.dirname(__file__), "durations.json")


def pytest_collection_modifyitems(config, items):
    """The longest tests first (their measured wall s in tests/durations.json, written by ``python bench/suite_cost.py
    --run --durations-out tests/durations.json``; tests not in it count 0 and keep their order). xdist's ``loadgroup``
    scheduler (pyproject's addopts) hands out the ``xdist_group`` modules first (each on one worker, whose module
    fixture then runs once), then one test at a time in this order: every worker starts on long tests and none of
    them is left to start last."""
    import json

    try:
        with open(_DURATIONS) as f:
            est = json.load(f)
    except (OSError, ValueError):
        return
    items.sort(key=lambda it: -float(est.get(it.nodeid, 0.0)))  # stable


@pytest.hookimpl(optionalhook=True)  # an xdist hook: unknown (and ignored) when xdist is not loaded
def pytest_xdist_auto_num_workers(config):
    """``-n auto``: two workers more than the machine has cores (at most 4). The suite waits on sockets, subprocesses
    and simulated flights half of its time (summed test wall 983 s for 470 CPU-s); the extra workers fill those waits
    (2 idle cores, bench/suite_cost.py --run: 323 s with 3 workers, 300 s with 4; 287 s with 4 and the longest tests
    first, one test at a time: ``--dist load --maxschedchunk 1`` -- now ``--dist loadgroup`` -- and tests/durations.json)."""
    return min(4, (os.cpu_count() or 1) + 2)
