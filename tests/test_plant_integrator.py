"""The plant integrator passes the blow-up point beta1 = beta2 = 0 (mod pi) accurately.

Along any smooth z(t) that crosses ``z4 + z3 - gamma1 omega z2 = 0`` the plant (2) goes
through ``sin(b2 - b1) = sin b1 sin b2 = 0`` (see ``agents/plant_integrator.py``). With a
prescribed smooth input u(t), the chained system (4) gives z(t) independently; the plant
integrated through the inverse feedback must map to the same z(t).
"""

from __future__ import annotations

import numpy as np
import pytest
from nhfleet.agents.chained import Transform, chained_rhs, omega, q_to_z, singular_margins, z_to_q
from nhfleet.agents.plant_integrator import ChartSegment, PlantState, integrate_plant
from scipy.integrate import solve_ivp

TF = Transform(l_r=0.5, rho=1.0, gamma1=1.0, gamma2=1.0)


def u_prescribed(t: float) -> np.ndarray:
    """A smooth open-loop input that drives z4 down through -z3 (the crossing)."""
    return np.array([[0.8 + 0.3 * np.cos(2 * t), -1.0 + 0.5 * np.sin(t), 0.4 * np.cos(3 * t)]])


def z_reference(z0: np.ndarray, t_end: float) -> solve_ivp:
    def rhs(t: float, z: np.ndarray) -> np.ndarray:
        return chained_rhs(z[None, :], u_prescribed(t), t, TF)[0]

    return solve_ivp(rhs, (0.0, t_end), z0, method="Radau", rtol=1e-12, atol=1e-13,
                     dense_output=True)


@pytest.mark.parametrize("k", [(0, 0), (1, 0), (0, 1)])
def test_plant_crosses_blowup_point_and_matches_chained_form(k: tuple[int, int]) -> None:
    # Start with z4 + z3 - gamma1 omega z2 = 0.06 (A < 0); u2 < 0 drives it through zero.
    z0 = np.array([0.1, 0.5, 0.2, -0.14, 0.3])
    ref = z_reference(z0, 1.0)
    ts = np.linspace(0, 1, 2001)
    a = np.array([(lambda z, t=t: z[3] + z[2] - TF.gamma1 * omega(t, TF.rho) * z[1])(ref.sol(t))
                  for t in ts])
    assert a[0] > 0 > a[-1], "the test input must make the trajectory cross the blow-up point"

    q0 = z_to_q(z0, 0.0, TF, branch=k)
    segments: list[ChartSegment] = []
    st, _ = integrate_plant(PlantState.from_q(q0[None, :]), 0.0, 1.0,
                            lambda t, s: u_prescribed(t), TF, rtol=1e-11, atol=1e-12,
                            on_segment=segments.append)
    assert any(seg.chart[0] for seg in segments), "the robot never used the (A, B) chart"
    assert not st.chart[0], "the robot should be back in the beta chart after the crossing"
    errs = []
    for seg in segments:
        for t in np.linspace(seg.t0, seg.t1, 20):
            errs.append(np.abs(seg.state(t).z(t, TF, None)[0] - ref.sol(t)).max())
    assert max(errs) < 1e-7
    # The end state is a genuine plant state whose Eq. (3) image is the reference z.
    np.testing.assert_allclose(q_to_z(st.q(), 1.0, TF)[0], ref.sol(1.0), atol=1e-7)
    # And the plant really went (numerically) through the singular point.
    margins = [singular_margins(seg.state(t).q())[0][0]
               for seg in segments for t in np.linspace(seg.t0, seg.t1, 200)]
    assert min(margins) < 1e-2


def test_regular_trajectory_stays_in_beta_chart() -> None:
    q0 = np.array([[1.0, -0.5, 0.3, 0.7, 2.1]])
    seen: list[ChartSegment] = []
    st, nfev = integrate_plant(PlantState.from_q(q0), 0.0, 0.2,
                               lambda t, s: np.array([[0.1, 0.0, 0.0]]), TF,
                               on_segment=seen.append)
    assert nfev > 0
    assert len(seen) == 1 and not seen[0].chart[0]
    assert np.isfinite(st.q()).all()
