"""Where a stream went quiet: one rule for `liveris eval` and `liveris info`.

A gap is a silence longer than GAP_PERIODS of the stream's median period and at least
GAP_MIN_NS: at 100 Hz five lost samples are 50 ms, which a scheduling hiccup makes; a
flight controller link that dropped or a motion capture that lost the body is more.
"""

from __future__ import annotations

import numpy as np

GAP_PERIODS = 5
GAP_MIN_NS = 100_000_000


def silences(t_ns: np.ndarray) -> tuple[float | None, np.ndarray]:
    """(the median period in ns, the indices i of sorted times where t[i + 1] - t[i] is
    a gap). The median is of the positive periods: repeated times are no rate."""
    t = np.asarray(t_ns)
    if len(t) < 3:
        return None, np.zeros(0, dtype=np.int64)
    d = np.diff(t)
    positive = d[d > 0]
    if len(positive) == 0:
        return None, np.zeros(0, dtype=np.int64)
    period = float(np.median(positive))
    return period, np.flatnonzero(d > max(GAP_PERIODS * period, GAP_MIN_NS))
