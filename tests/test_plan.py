"""`plan()` as a library call: the same inputs give the same plan; new values, no recompile."""

from __future__ import annotations

import dataclasses
import tomllib

import jax
import jax.monitoring
import numpy as np
import pytest
from test_cli import TINY

from fdsjax import Scenario, plan, plan_document
from fdsjax._verify import _radar_distance


@pytest.fixture(scope="module")
def scenario():
    return Scenario.from_dict(tomllib.loads(TINY.format(range0=500)))


def _doc(scen):
    d = plan_document(plan(scen), scen)
    d.pop("timing")  # wall-clock times, the only thing allowed to differ
    return d


def test_plan_is_deterministic(scenario):
    first, second = _doc(scenario), _doc(scenario)
    assert first == second
    other = _doc(scenario.replace(planner=dataclasses.replace(scenario.planner, seed=11)))
    # The seed matters, so the equality above is not vacuous. (Not the routes: on this small
    # scenario the gradient polish can take both seeds to the same route from its
    # seed-independent straight-line start; the DE's convergence history differs.)
    assert other["convergence"]["pairs"] != first["convergence"]["pairs"]


class _CompileCounter:
    """Counts XLA backend compilations through jax.monitoring (public, no private caches)."""

    def __init__(self):
        self.n = 0
        self.on = False
        jax.monitoring.register_event_duration_secs_listener(self)

    def __call__(self, name, duration, **kw):
        if self.on and name == "/jax/core/compile/backend_compile_duration":
            self.n += 1


def test_plan_does_not_recompile_for_new_values_of_the_same_shapes(scenario, no_compile_cache):
    counter = _CompileCounter()
    plan(scenario)
    counter.on = True
    moved = scenario.replace(
        planner=dataclasses.replace(scenario.planner, seed=5),
        radars=[dataclasses.replace(r, center=(r.center[0] - 3, r.center[1] + 2, r.center[2]),
                                    radius=r.radius * 1.1) for r in scenario.radars],
        nofly=[dataclasses.replace(z, radius=z.radius * 0.9) for z in scenario.nofly],
    )
    p = plan(moved)
    counter.on = False
    assert counter.n == 0
    # ... and the new values were used: the reported radar distances are to the moved radar.
    for i, traj in enumerate(np.asarray(p.trajectory, np.float64)):
        d, _ = _radar_distance(traj, moved.radars[0].center)
        assert float(p.radar_distance[i, 0]) == pytest.approx(d, rel=1e-5, abs=1e-4)
    # The counter does see compilations (so the 0 above is a measurement, not a dead hook).
    counter.on = True
    jax.jit(lambda x: x * 3.0 + 1.0)(np.float32(2.0))
    counter.on = False
    assert counter.n == 1


def test_plan_timing_splits_the_stages(scenario):
    timing: dict = {}
    plan(scenario, timing=timing)
    st = timing["stages"]
    polish = {"polish"} if scenario.planner.gradient_polish else set()
    if polish and scenario.planner.refine_factor > 1:
        polish.add("refine")  # fdsjax._refine, after the assignment
    assert set(st) == {"pairs", "check_pairs", "assignment_host", "assignment", "checks"} | polish
    for v in st.values():
        assert v["compile_s"] >= 0 and v["run_s"] >= 0
    assert timing["run_s"] == pytest.approx(sum(v["run_s"] for v in st.values()))
    assert timing["compile_s"] == pytest.approx(sum(v["compile_s"] for v in st.values()))
    assert st["pairs"]["run_s"] > 0 and st["assignment"]["run_s"] > 0
    doc = plan_document(plan(scenario), scenario, timing=timing)
    assert doc["timing"]["stages"]["check_pairs"] == st["check_pairs"]


def test_plan_runs_the_strict_assignment_stage_when_a_lookup_missed(scenario, monkeypatch):
    """`plan` compiles the assignment stage without the separation table's fallback first
    (``strict=False``); when that stage says some lookup was not found, its outputs are
    discarded and the strict stage runs: here a stand-in for the first stage reports a miss
    with a wrong assignment, and the plan is still the strict one."""
    import fdsjax._plan as plan_mod

    want = _doc(scenario)
    real = plan_mod.compile_stage
    calls = []

    def stage_spy(fn, *args, **kwargs):
        run = real(fn, *args, **kwargs)
        if fn is not plan_mod._assign_stage:
            return run
        calls.append(args[-1])
        if args[-1]:  # strict
            return run

        def missed(*a, **k):
            perm, best, methods, hist, _ = run(*a, **k)
            return perm[::-1], best, methods, hist, jax.numpy.array(False)

        return missed

    monkeypatch.setattr(plan_mod, "compile_stage", stage_spy)
    said = []
    got = plan_document(plan(scenario, progress=said.append), scenario)
    got.pop("timing")
    assert calls == [False, True]
    assert any("lookup missed" in s for s in said)
    assert got == want


def test_plan_keys_are_jax_split_without_a_program():
    # plan()'s two keys (pairs, assignment) for a seed: jr.split(jr.key(seed))'s key data bit
    # for bit (JAX's own split, the reference), computed without compiling a program.
    import jax.random as jr

    from fdsjax._plan import _plan_keys

    seeds = [0, 1, 11, 4242, 2**31 - 1]
    counter = _CompileCounter()
    counter.on = True
    got = [_plan_keys(s) for s in seeds]
    counter.on = False
    assert counter.n == 0
    for s, keys in zip(seeds, got):
        ref = jr.split(jr.key(s))
        assert len(keys) == 2
        for k, r in zip(keys, ref):
            assert jr.key_impl(k) == jr.key_impl(r)
            assert np.array_equal(np.asarray(jr.key_data(k)), np.asarray(jr.key_data(r))), s
    # A key given is split by jr.split itself.
    k = jr.key(7)
    for a, b in zip(_plan_keys(0, k), jr.split(k)):
        assert np.array_equal(np.asarray(jr.key_data(a)), np.asarray(jr.key_data(b)))
