"""The load benchmark, small: concurrent logged-in sessions through the robot API while an
adaptation trains in the background worker. No request may fail; the job must really run
during the loaded phase. (Latency targets are the benchmark's to judge, on a quiet machine.)"""

from __future__ import annotations

import pytest

from benchmarks.load import run

pytestmark = pytest.mark.slow


def test_concurrent_sessions_with_a_job_running_lose_no_request(test_checkpoint):
    r = run(quick=True, checkpoint=str(test_checkpoint), sessions=3, questions=4)
    assert r["failed_requests"] == 0, (r["idle"]["errors"], r["with_adaptation"]["errors"])
    assert r["requests_served"] == 2 * 3 * (1 + 4)
    busy = r["with_adaptation"]
    assert busy["job_steps_during_phase"] > 0 and busy["job_still_training"]
    for phase in (r["idle"], busy):
        assert phase["ask"]["n"] == 12 and phase["ask"]["p50_ms"] > 0
    assert r["p95_ratio"] is not None
