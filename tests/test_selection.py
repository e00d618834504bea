"""In-place order statistics of the numba kernels against numpy."""
import numpy as np
import pytest

from fringescan.core.selection import median, select, small_median


@pytest.mark.parametrize("seed", [0, 1])
def test_medians_and_selection_match_numpy(seed):
    rng = np.random.default_rng(seed)
    for k in list(range(1, 40)) + [101, 500]:
        for ties in (False, True):
            v = rng.integers(0, 5, k).astype(np.float64) if ties else rng.normal(size=k)
            assert median(v.copy(), k) == np.median(v)
            if k <= 40:
                assert small_median(v.copy(), k) == np.median(v)
            r = int(rng.integers(0, k))
            assert select(v.copy(), k, r) == np.sort(v)[r]
    # only the first k values count; the rest of the buffer is scratch
    buf = np.array([3.0, 1.0, 2.0, -50.0, 99.0])
    assert median(buf, 3) == 2.0 and small_median(np.array([5.0, 4.0, 100.0]), 2) == 4.5
