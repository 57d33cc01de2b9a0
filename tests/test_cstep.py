"""The compiled per-period step (agents/_cstep.c, nhfleet.agents.cstep) against the scipy path.

(a) the same lockstep fleet trajectory, compiled vs scipy path, on every paper case, both
    holds, over the first seconds (Case 1 crosses the blow-up point near t = 0.86 s), and
    over the full 30 s for Case 1 law (22) and Case 2 tau = 0.5 s (the crossing near
    t = 23.8 s); (b) the transform (3)/(34), the law (17)-(31), the inverse feedback, the
    plant (2), the steering-chart field and Eq. (4) at random states against the numpy
    modules; (c) the chart switch through the blow-up point, the genuine singular set, the
    evaluation budget and the saturated fallback; (d) the choice of implementation.
No test here measures wall-clock time.
"""

from __future__ import annotations

import functools
import os
import subprocess
import sys

import numpy as np
import pytest
from nhfleet.agents import cstep
from nhfleet.agents.chained import (
    SingularStateError,
    Transform,
    chained_rhs,
    q_to_z,
    singular_margins,
    u_to_nu,
)
from nhfleet.agents.law import control_input
from nhfleet.agents.plant import plant_rhs
from nhfleet.agents.plant_integrator import (
    IntegrationBudgetError,
    PlantState,
    _rhs,
    chart_to_z,
    integrate_plant,
)
from nhfleet.agents.sampled import Sample, SampledAgent, held_value
from runtime_helpers import REPO, lockstep_in_process

#: Every test but the fallback's needs the compiled step built (``pip install -e .``).
needs_c = pytest.mark.skipif(not cstep.available(),
                             reason="nhfleet.agents._cstep is not built (pip install -e .)")

TF = Transform(l_r=0.5, rho=1.0, gamma1=1.0, gamma2=1.0)
PAPER_CASES = ["paper-case1-eq17", "paper-case1-eq22", "paper-case2-eq31-tau0.5",
               "paper-case2-eq31-tau2.5", "case2-eq27-tau0.5", "formation-square-eq22"]
LONG = {("paper-case1-eq22", "foh"), ("paper-case2-eq31-tau0.5", "foh")}
#: How far the two implementations may drift apart in any z component (both integrate
#: each period to rtol 1e-10; measured: <= 1e-10).
TRAJECTORY_TOL = 1e-6


# ---------------------------------------------------------------------- (a) trajectories
@functools.cache
def _fleet(name: str, hold: str, duration: float, step: str) -> tuple[np.ndarray, tuple]:
    """z (K+1, N, 5) and the per-robot counters of a lockstep run with one implementation."""
    flags: list = []

    def record(k: int, agents: list[SampledAgent]) -> None:
        if k == 0:
            flags.extend([] for _ in agents)
        for a, f in zip(agents, flags, strict=True):
            f.append((bool(a.state.chart[0]), a.saturated_periods))

    Z = lockstep_in_process(name, hold, duration, step=step, offsets=True, on_period=record)
    return Z, tuple(tuple(f) for f in flags)


@needs_c
@pytest.mark.parametrize("name, hold", [
    # the two 30 s runs take half a minute of CPU each on the scipy path: `make test` only
    pytest.param(n, h, marks=pytest.mark.slow) if (n, h) in LONG else (n, h)
    for n in PAPER_CASES for h in ("foh", "zoh")])
def test_compiled_and_scipy_paths_give_the_same_lockstep_trajectory(name: str, hold: str):
    duration = 30.0 if (name, hold) in LONG else 2.0
    Zc, flags_c = _fleet(name, hold, duration, "c")
    Zp, flags_p = _fleet(name, hold, duration, "python")
    assert Zc.shape == Zp.shape == (round(duration / 0.02) + 1, Zc.shape[1], 5)
    assert np.all(np.isfinite(Zc))
    err = np.abs(Zc - Zp).max()
    assert err < TRAJECTORY_TOL, f"{name} {hold}: max |dz| = {err:.3g}"
    # the same periods end in the steering chart, and none needed the saturated fallback
    assert flags_c == flags_p
    assert all(f[-1][1] == 0 for f in flags_c)


@needs_c
@pytest.mark.slow
def test_the_long_runs_really_use_the_steering_chart():
    for name, hold in LONG:
        _, flags = _fleet(name, hold, 30.0, "c")
        assert any(chart for f in flags for chart, _ in f), name
    # Case 2, tau = 0.5 s: the crossing near t = 23.8 s is inside the steering chart
    _, flags = _fleet("paper-case2-eq31-tau0.5", "foh", 30.0, "c")
    late = [k for f in flags for k, (chart, _) in enumerate(f) if chart and k * 0.02 > 23.0]
    assert late, "no robot entered the (A, B) chart after t = 23 s"


# ---------------------------------------------------------------------- (b) pieces
def _random_state(rng: np.random.Generator) -> np.ndarray:
    """A plant state at least 0.05 from both singular sets."""
    while True:
        q = np.array([rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-4, 4),
                      rng.uniform(-4, 4), rng.uniform(-4, 4)])
        m1, m2 = singular_margins(q)
        if m1 > 0.05 and m2 > 0.05:
            return q


def _random_neighbours(rng: np.random.Generator, t: float) -> list[tuple[float, Sample]]:
    out = []
    for _ in range(rng.integers(0, 4)):
        s = Sample(td=t - rng.uniform(0, 0.1), t=t - rng.uniform(0.1, 0.6),
                   z=tuple(rng.normal(size=5)), zdot=tuple(rng.normal(size=5)), seq=1)
        out.append((float(rng.uniform(0.2, 2.0)), s))
    return out


def _close(a, b, what: str, rtol: float = 1e-12) -> None:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    scale = max(1.0, float(np.abs(b).max()))
    assert np.abs(a - b).max() <= rtol * scale, f"{what}: {a} vs {b}"


@needs_c
@pytest.mark.parametrize("hold", ["foh", "zoh", "given"])
def test_transform_law_feedback_and_plant_match_the_numpy_modules(hold: str):
    rng = np.random.default_rng({"foh": 1, "zoh": 2, "given": 3}[hold])
    for _ in range(200):
        t = float(rng.uniform(0, 30))
        q = _random_state(rng)
        tf = Transform(l_r=rng.uniform(0.2, 1.0), rho=rng.uniform(0.5, 2.0),
                       gamma1=rng.uniform(0.5, 2.0), gamma2=rng.uniform(0.5, 2.0))
        offset = rng.normal(size=2) if rng.random() < 0.5 else None
        gains = tuple(float(g) for g in rng.uniform(0, 2, size=3))
        horizon = float(rng.uniform(0.0, 0.1))
        nbs = _random_neighbours(rng, t)
        degree = sum(w for w, _ in nbs)
        u_given = rng.normal(size=3)
        got = cstep.evaluate(t, q, tf, hold=hold, u=u_given,
                             neighbours=[(w, s.z, s.zdot, s.td) for w, s in nbs],
                             degree=degree, gains=gains, offset=offset, horizon=horizon)
        z = q_to_z(q, t, tf, offset)
        _close(got["z"], z, "z (Eq. 3/34)")
        S = np.zeros(5)
        for w, s in nbs:
            S += w * held_value(s, t, "foh" if hold == "foh" else "zoh", horizon)
        _close(got["S"], S, "neighbour sum")
        u = u_given if hold == "given" else control_input(t, z, S, degree, *gains, tf)
        _close(got["u"], u, "law (17)-(31)")
        nu = u_to_nu(q, u, t, tf, offset)
        _close(got["nu"], nu, "u -> nu (Eq. 3, corrected u3)", 1e-11)
        _close(got["dx"], plant_rhs(q, nu, tf.l_r), "plant (2)", 1e-11)
        _close(got["zdot"], chained_rhs(z, u, t, tf), "Eq. (4)")
        _close(got["margins"], singular_margins(q), "margins")


@needs_c
def test_the_steering_chart_field_matches_the_integrators():
    rng = np.random.default_rng(7)
    for _ in range(200):
        t = float(rng.uniform(0, 30))
        x = np.array([rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-4, 4),
                      rng.uniform(-0.05, 0.05), rng.uniform(-5, 5)])
        st = PlantState(x.reshape(1, 5), np.array([True]), rng.integers(-2, 3, (1, 2)) * 1.0)
        offset = rng.normal(size=2)
        nbs = _random_neighbours(rng, t)
        degree, gains = sum(w for w, _ in nbs), (0.5, 1.0, 1.5)
        got = cstep.evaluate(t, st, TF, hold="foh", degree=degree, gains=gains, offset=offset,
                             neighbours=[(w, s.z, s.zdot, s.td) for w, s in nbs])
        z = chart_to_z(st.x, st.chart, st.k, t, TF, offset[None, :])
        _close(got["z"], z[0], "z in the (A, B) chart")
        S = sum((w * held_value(s, t, "foh") for w, s in nbs), np.zeros(5))
        u = control_input(t, z[0], S, degree, *gains, TF)
        dx = _rhs(t, st.x, st.chart, st.k, u[None, :], z, TF, offset[None, :])
        _close(got["dx"], dx[0], "steering-chart field")


# ---------------------------------------------------------------------- (c) charts, errors
def _q_of_ab(A: float, B: float) -> np.ndarray:
    """A plant state with steering coordinates (A, B) (tan b1 = 2A/(1+B), tan b2 = 2A/(B-1))."""
    return np.array([0.2, -0.1, 0.3, np.arctan(2 * A / (1 + B)), np.arctan(2 * A / (B - 1))])


@needs_c
@pytest.mark.parametrize("t1", [0.1, 0.2])
def test_the_chart_switch_through_the_blow_up_point(t1: float):
    # u = (0, 1, 0): A = 0.1 - t, B = 3 exactly; A = 0 at t = 0.1 is the blow-up point
    q0, u = _q_of_ab(0.1, 3.0), np.array([0.0, 1.0, 0.0])
    st, nfev, mmin, switches = cstep.integrate_period(q0, 0.0, t1, TF, u=u)
    ref, _ = integrate_plant(PlantState.from_q(q0[None, :]), 0.0, t1,
                             lambda t, s: u[None, :], TF, rtol=1e-10, atol=1e-11)
    assert switches == (1 if t1 == 0.1 else 2)  # entered (and, by t = 0.2, left) (A, B)
    assert st.chart[0] == ref.chart[0] == (t1 == 0.1)
    assert np.abs(st.x - ref.x).max() < 1e-10
    exact = q_to_z(_q_of_ab(0.1 - t1, 3.0), t1, TF) if t1 == 0.2 else None
    if exact is not None:
        np.testing.assert_allclose(st.z(t1, TF, None)[0], exact, atol=1e-10)
    assert mmin[1] < 1e-4 and 0 < nfev < 500


@needs_c
@pytest.mark.parametrize("rtol", [1e-10, 1e-6, 1e-3, 1e-2])
@pytest.mark.parametrize("speed", [0.05, 0.5, 5.0])
def test_the_integrator_never_steps_across_the_blow_up_point(rtol: float, speed: float):
    # at loose tolerances a step could jump over the whole neighbourhood of the blow-up
    # point; its stages probe it, and the step is halved until the event is seen
    q0, t1 = _q_of_ab(0.1, 3.0), 0.2 / speed
    st, _, _, switches = cstep.integrate_period(q0, 0.0, t1, TF, u=[0.0, speed, 0.0],
                                                rtol=rtol, atol=rtol / 10)
    assert switches == 2 and not st.chart[0]
    exact = q_to_z(_q_of_ab(-0.1, 3.0), t1, TF)
    assert np.abs(st.z(t1, TF, None)[0] - exact).max() < 1e3 * rtol


@needs_c
def test_the_genuine_singular_set_is_an_error_on_both_paths():
    # |A| = 2e6 held while B grows: both margins fall below delta with sin(b2 - b1) ~ 1e-8
    A, u = 2e6, np.array([0.0, 0.0, -5e7])
    q0 = _q_of_ab(A, 2 * A / np.tan(0.197))
    with pytest.raises(SingularStateError, match="z4 unbounded") as c_err:
        cstep.integrate_period(q0, 0.0, 0.1, TF, u=u, robot=3)
    assert "robot 3" in str(c_err.value)
    with pytest.raises(SingularStateError, match="z4 unbounded") as p_err:
        integrate_plant(PlantState.from_q(q0[None, :]), 0.0, 0.1, lambda t, s: u[None, :], TF)
    at = [float(str(e.value).split("t = ")[1].split(" s")[0]) for e in (c_err, p_err)]
    assert abs(at[0] - at[1]) < 1e-6


@needs_c
def test_the_evaluation_budget():
    q0 = np.array([0.0, 0.0, 0.3, 0.6, 2.2])
    with pytest.raises(IntegrationBudgetError) as info:
        cstep.integrate_period(q0, 0.0, 0.1, TF, u=[50.0, 1e4, -1e4], max_nfev=300)
    assert isinstance(info.value, SingularStateError)
    assert info.value.nfev == 300 and 0.0 <= info.value.t < 0.1
    _, nfev, _, _ = cstep.integrate_period(q0, 0.0, 0.02, TF, u=[1.0, 0.2, -0.1])
    assert nfev < 100


@needs_c
@pytest.mark.parametrize("step", ["c", "python"])
def test_an_agent_out_of_budget_saturates_and_then_holds(step: str):
    q0 = np.array([0.0, 0.0, 0.3, 0.6, 2.2])
    agent = SampledAgent(1, np.zeros(1), 0.0, 0.0, 0.0, TF, q0, period=0.02, max_nfev=5,
                         step=step)
    agent.start()
    assert agent.step() is False
    assert (agent.saturated_periods, agent.budget_periods, agent.held_periods) == (1, 1, 1)
    assert np.array_equal(agent.q(), q0) and agent.k == 1
    assert "budget" in agent.last_error and "state held" in agent.last_error


@needs_c
def test_the_compiled_saturated_fallback_respects_the_wheel_limits():
    q0 = np.array([0.0, 0.0, 0.3, 0.6, 2.2])
    lim = np.array([1.0, 2.0, 3.0])
    agents = {s: SampledAgent(1, np.zeros(1), 0.0, 0.0, 0.0, TF, q0, period=0.1, nu_limit=lim,
                              max_nfev=300, step=s) for s in ("c", "python")}
    a = agents["c"]
    a.start()
    assert a._compiled is not None
    P = a._compiled.params  # an input whose wheel rates are far beyond the limits
    P[cstep.P_HOLD] = cstep.HOLD_CODES["given"]
    P[[cstep.P_U1, cstep.P_U2, cstep.P_U3]] = (50.0, 1e4, -1e4)
    assert a.step() is False and a.saturated_periods == a.budget_periods == 1
    assert a.held_periods == 0
    new = a.q()
    assert abs(new[3] - q0[3]) <= 2.0 * 0.1 + 1e-9 and abs(new[4] - q0[4]) <= 3.0 * 0.1 + 1e-9
    assert abs(new[3] - q0[3]) > 0.1
    ref = agents["python"]._saturated_step(0.0, 0.1, lambda t, s: np.array([[50.0, 1e4, -1e4]]))
    np.testing.assert_allclose(new, ref.q()[0], atol=1e-6)


@needs_c
def test_a_non_finite_neighbour_is_never_passed_on_by_the_compiled_step():
    agent = SampledAgent(1, np.array([0.0, 1.0]), 0.0, 0.0, 0.0, TF,
                         np.array([0.0, 0.0, 0.3, 0.6, 2.2]), period=0.02, step="c")
    agent.deliver(2, Sample(0.0, 0.0, (1.0,) * 5, (0.0,) * 5, -1))
    agent.start()
    agent.deliver(2, Sample(0.0, 0.0, (np.inf,) * 5, (0.0,) * 5, 0))
    agent.advance_links(0.0)
    assert agent.step() is False and agent.nonfinite_periods >= 1
    for v in (agent.q(), agent.z(), agent.u, agent.zdot, agent.nu()):
        assert np.all(np.isfinite(v)), v


@needs_c
def test_the_agent_accessors_agree_between_paths():
    agents = {}
    for s in ("c", "python"):
        a = SampledAgent(2, np.array([0.7, 0.0]), 0.5, 0.5, 0.5, TF,
                         np.array([0.4, -0.2, 0.3, 0.6, 2.2]), np.array([1.0, -0.5]),
                         period=0.02, step=s)
        a.deliver(1, Sample(0.0, 0.0, (0.1, 0.2, 0.3, 0.4, 0.5), (0.0,) * 5, -1))
        a.start()
        for k in range(5):
            a.deliver(1, Sample(a.t, a.t, (0.1,) * 5, (0.01,) * 5, k))
            a.advance_links(a.t)
            assert a.step()
        agents[s] = a
    c, p = agents["c"], agents["python"]
    assert c.implementation == "c" and p.implementation == "python"
    for name in ("z", "q", "nu", "margins"):
        np.testing.assert_allclose(getattr(c, name)(), getattr(p, name)(), rtol=1e-9,
                                   atol=1e-12, err_msg=name)
    for name in ("u", "zdot", "margins_min"):
        np.testing.assert_allclose(getattr(c, name), getattr(p, name), rtol=1e-9, atol=1e-12)
    assert c.k == p.k == 5 and c.t == p.t and 0 < c.nfev
    z = c.z()
    z[:] = 0.0  # the accessors return copies
    assert np.any(c.z() != 0.0)


# ---------------------------------------------------------------------- (d) selection
@needs_c
def test_the_step_is_chosen_by_argument_and_environment(monkeypatch):
    monkeypatch.delenv(cstep.ENV, raising=False)
    assert cstep.select_step() == "c"
    assert cstep.select_step("python") == "python" and cstep.select_step("auto") == "c"
    monkeypatch.setenv(cstep.ENV, "python")
    assert cstep.select_step() == "python"
    q0 = np.array([0.0, 0.0, 0.3, 0.6, 2.2])
    assert SampledAgent(1, np.zeros(1), 0, 0, 0, TF, q0).implementation == "python"
    assert SampledAgent(1, np.zeros(1), 0, 0, 0, TF, q0, step="c").implementation == "c"
    monkeypatch.setenv(cstep.ENV, "C")
    assert cstep.select_step() == "c"
    monkeypatch.setenv(cstep.ENV, "fortran")
    with pytest.raises(ValueError, match="NHFLEET_STEP"):
        cstep.select_step()


def test_an_unbuilt_compiled_step_falls_back_or_says_how_to_build_it(monkeypatch):
    monkeypatch.setattr(cstep, "_cstep", None)
    monkeypatch.setattr(cstep, "_IMPORT_ERROR", "No module named 'nhfleet.agents._cstep'")
    monkeypatch.delenv(cstep.ENV, raising=False)
    assert not cstep.available() and cstep.select_step() == "python"
    q0 = np.array([0.0, 0.0, 0.3, 0.6, 2.2])
    agent = SampledAgent(1, np.zeros(1), 0.0, 0.0, 0.0, TF, q0, period=0.02)
    agent.start()
    assert agent.implementation == "python" and agent.step()
    monkeypatch.setenv(cstep.ENV, "c")
    with pytest.raises(cstep.CStepUnavailableError, match=r"pip install -e \.") as info:
        SampledAgent(1, np.zeros(1), 0.0, 0.0, 0.0, TF, q0)
    assert "_cstep.c" in str(info.value) and "NHFLEET_STEP=python" in str(info.value)
    assert isinstance(info.value, ImportError)


@needs_c
def test_the_compiled_path_does_not_import_scipy():
    # the integrator (scipy.integrate, and scipy.optimize for its events) is imported only
    # on the scipy path; whatever else imports scipy (graph algorithms) is not the step's
    code = (
        "import sys, numpy as np\n"
        "from nhfleet.agents.chained import Transform\n"
        "from nhfleet.agents.sampled import Sample, SampledAgent\n"
        "a = SampledAgent(1, np.array([0.0, 1.0]), 0.5, 0.5, 0.5, Transform(),\n"
        "                 np.array([0.0, 0.0, 0.3, 0.6, 2.2]))\n"
        "a.deliver(2, Sample(0.0, 0.0, (1.0,) * 5, (0.0,) * 5, -1))\n"
        "a.start()\n"
        "for k in range(60):\n"
        "    a.advance_links(a.t); a.step(); a.z(); a.q(); a.nu(); a.margins()\n"
        "assert a.implementation == 'c', a.implementation\n"
        "print(sorted(m for m in sys.modules if m.startswith(('scipy.integrate',\n"
        "                                                     'scipy.optimize'))))\n"
    )
    env = {k: v for k, v in os.environ.items() if k != cstep.ENV}
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", out.stdout
