"""The benchmarks' shared harness: percentiles by hand, summaries, the timer, the machine's facts."""

import time

import numpy as np
import pytest

from robot_dift.bench import harness


def test_percentile_and_summary_by_hand():
    xs = [5.0, 1.0, 4.0, 2.0, 3.0]
    assert harness.percentile(xs, 90) == pytest.approx(4.6)  # 4 + 0.6 * (5 - 4)
    assert harness.percentile(xs, 50) == 3.0 and harness.percentile([7.0], 99) == 7.0
    assert harness.percentile(xs, 99) == pytest.approx(np.percentile(xs, 99))  # numpy's default method
    assert harness.sample_stats(xs, "median", "p90", "mean", "min", "max") == pytest.approx(
        {"median": 3.0, "p90": 4.6, "mean": 3.0, "min": 1.0, "max": 5.0}
    )
    with pytest.raises(ValueError, match="unknown statistic 'p9x'"):
        harness.sample_stats(xs, "p9x")


def test_timer_and_machine_facts():
    with harness.Timer() as t:
        time.sleep(0.01)
    assert t.seconds >= 0.01 and t.end - t.start == t.seconds and 0 <= t.cpu_seconds < t.seconds
    facts = harness.describe_machine("platform", cpus="cpu_count")
    assert list(facts) == ["platform", "cpus"] and facts["cpus"] >= 1
    assert len(harness.load_average(2)) == 3 and harness.load_1min() >= 0
    with pytest.raises(ValueError, match="unknown machine fact"):
        harness.describe_machine("gpu")
