"""benchmarks/bench_factor_response.py's split of the transitions into thirds by pace."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from bench_factor_response import thirds  # noqa: E402


def test_thirds_rank_by_pace_and_read_each_third_alone():
    """Nine transitions: the three calm ones follow their request exactly, the three lively
    ones ignore it, the middle ones follow half; given out of order, so the ranking matters."""
    pace = np.array([5.0, 1.0, 3.0, 5.5, 1.2, 3.1, 6.0, 0.8, 2.9])
    follow = np.where(pace < 2, 1.0, np.where(pace < 4, 0.5, 0.0))
    per_job, refs = {}, {}
    for s in (0.5, 1.0, 1.5):
        req = pace * s
        gen = pace + follow * (req - pace)
        per_job[s] = (req, gen)
        refs[s] = (np.maximum(req, 1.0), np.full_like(req, 2.0))
    rows = thirds(per_job, refs)
    assert [r[0] for r in rows] == ["calm", "middle", "lively"] and [r[1] for r in rows] == [3, 3, 3]
    assert rows[0][2:4] == (0.8, 1.2) and rows[2][2:4] == (5.0, 6.0)
    np.testing.assert_allclose([r[5] for r in rows], [1.0, 0.5, 0.0])
    # a floor at 1 cm/frame: the calm third (paces 0.8 to 1.2) is held at 1.0 at scale 0.5 and asks
    # 1.5 on average at 1.5, so its reference is (1.5 - 1.0) / (1.5 - 0.5) x 1.0 = 0.5; the others are 1
    np.testing.assert_allclose([r[6] for r in rows], [0.5, 1.0, 1.0])
    np.testing.assert_allclose([r[7] for r in rows], [0.0, 0.0, 0.0])
