"""A fleet's statuses stay near STATUS_FLEET_RATE_HZ a second, whatever its size."""

import pytest
from nhfleet.agents.reporting import (
    STATUS_FLEET_RATE_HZ,
    STATUS_INTERVAL_S,
    status_interval_s,
)


@pytest.mark.parametrize("n", [1, 4, 16, 100])
def test_small_fleets_report_once_a_second(n: int) -> None:
    assert status_interval_s(n) == STATUS_INTERVAL_S == 1.0


@pytest.mark.parametrize("n", [101, 250, 1000, 5000])
def test_large_fleets_keep_the_fleet_rate(n: int) -> None:
    assert status_interval_s(n) > STATUS_INTERVAL_S
    assert n / status_interval_s(n) == pytest.approx(STATUS_FLEET_RATE_HZ)


def test_a_thousand_robots_report_every_ten_seconds() -> None:
    assert status_interval_s(1000) == pytest.approx(10.0)
