"""Order statistics for numba kernels, in place in a caller's scratch buffer (no allocation per call)."""
from __future__ import annotations

import numba


@numba.njit(cache=True, nogil=True)
def select(buf, k, r):
    """The r-th smallest of buf[:k] (Hoare's quickselect, in place)."""
    lo, hi = 0, k - 1
    while lo < hi:
        pivot = buf[(lo + hi) // 2]
        i, j = lo, hi
        while i <= j:
            while buf[i] < pivot:
                i += 1
            while buf[j] > pivot:
                j -= 1
            if i <= j:
                buf[i], buf[j] = buf[j], buf[i]
                i += 1
                j -= 1
        if r <= j:
            hi = j
        elif r >= i:
            lo = i
        else:
            break
    return buf[r]


@numba.njit(cache=True, nogil=True)
def median(buf, k):
    """Median of buf[:k] (k >= 1), reordering it: insertion sort when short, else quickselect."""
    if k <= 16:
        return small_median(buf, k)
    hi = select(buf, k, k // 2)
    if k % 2 == 1:
        return hi
    # the lower middle is the largest of the values quickselect left below k // 2
    lo = buf[0]
    for q in range(1, k // 2):
        lo = max(lo, buf[q])
    return 0.5 * (lo + hi)


@numba.njit(cache=True, nogil=True)
def small_median(buf, k):
    """Median of buf[:k] (k >= 1) by insertion sort in place: for short buffers, cheaper than
    np.median's copy and partition."""
    for i in range(1, k):
        v = buf[i]
        j = i - 1
        while j >= 0 and buf[j] > v:
            buf[j + 1] = buf[j]
            j -= 1
        buf[j + 1] = v
    return buf[k // 2] if k % 2 == 1 else 0.5 * (buf[k // 2 - 1] + buf[k // 2])
