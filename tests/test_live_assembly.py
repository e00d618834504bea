"""Triplet checks, assembly by sequence number, and the drop-oldest queue (synthetic images)."""
from __future__ import annotations

import threading

import numpy as np
import pytest

from fringescan.core.records import Triplet
from fringescan.drivers.base import CapturedImage
from fringescan.live import Counters, FrameQueue, TripletAssembler, triplet_fault


def fringe_triplet(seed, period_px, size=(96, 64), modulation=0.45):
    """The method's image model on a textured, shaded surface: Ip = Ib + Ia sin(phi), In = Ib - Ia sin(phi),
    It = Ib + Ia, with a smooth albedo and noise."""
    rng = np.random.default_rng(seed)
    w, h = size
    y, x = np.mgrid[0:h, 0:w].astype(float)
    albedo = 0.5 + 0.3 * np.sin(x / 17.0 + rng.uniform(0, 6)) * np.cos(y / 13.0)
    ib = 200 * albedo * 0.5
    ia = ib * modulation / 0.5
    phi = 2 * np.pi * x / period_px + 0.3 * np.sin(y / 20.0) + rng.uniform(0, 6)

    def img(a):
        return np.clip(a + rng.normal(0, 1.5, a.shape), 0, 255).astype(np.uint8)

    return img(ib + ia * np.sin(phi)), img(ib - ia * np.sin(phi)), img(ib + ia)


@pytest.mark.parametrize("seed,period", [(0, 9.0), (1, 14.5), (2, 23.0)])
def test_clean_triplets_pass_and_torn_ones_fail(seed, period):
    pos, neg, white = fringe_triplet(seed, period)
    assert triplet_fault(Triplet(pos, neg, white)) is None
    # the camera exposed the previous pattern: neg shows pos again
    assert "anti-correlated" in triplet_fault(Triplet(pos, pos.copy(), white))
    # white and neg swapped (out of order)
    assert "white not brighter" in triplet_fault(Triplet(pos, white, neg))
    # pos exposed while white was still on screen
    assert triplet_fault(Triplet(white.copy(), neg, white)) is not None
    # half torn: the lower half of neg still shows pos (rolling change during the exposure)
    torn = neg.copy()
    torn[32:] = pos[32:]
    assert "anti-correlated" in triplet_fault(Triplet(pos, torn, white))
    # colour images are judged on grey
    rgb = [np.repeat(a[:, :, None], 3, axis=2) for a in (pos, neg, white)]
    assert triplet_fault(Triplet(*rgb)) is None


def _images(seed, n, cams=("left", "right"), device_seq=None):
    trip = fringe_triplet(seed, 12.0)
    out = []
    for k, pattern in enumerate(("pos", "neg", "white")):
        for cam in cams:
            ds = 3 * n + k if device_seq is None else device_seq[(cam, k)]
            raw = CapturedImage(cam, "", ds, 1000 * (3 * n + k), trip[k])
            out.append(raw.tagged(pattern=pattern, sequence=3 * n + k))
    return out


def test_assembly_by_sequence_number_not_arrival_order():
    counters = Counters()
    asm = TripletAssembler(counters)
    imgs = _images(0, 0)
    rng = np.random.default_rng(4)
    done = [asm.add(imgs[i]) for i in rng.permutation(len(imgs))]  # any arrival order
    got = [d for d in done if d is not None]
    assert len(got) == 1 and got[0][0] == 0
    n, trips = got[0]
    assert np.array_equal(trips["left"].white, imgs[-1].pixels)
    assert counters.triplets_accepted == 1


def test_incomplete_late_duplicate_and_backwards_triplets_are_discarded_and_counted():
    counters = Counters()
    asm = TripletAssembler(counters)
    first = _images(1, 0)
    for img in first[:-1]:  # the right camera's white of triplet 0 is lost
        assert asm.add(img) is None
    for img in _images(2, 1):
        result = asm.add(img)
    assert result is not None and result[0] == 1
    assert counters.discarded_incomplete == 1
    assert asm.add(first[-1]) is None  # arrives after triplet 1 closed it
    assert counters.discarded_out_of_order == 1
    dup = _images(3, 2)
    asm.add(dup[0])
    asm.add(dup[0])  # the same camera/pattern twice
    assert counters.discarded_out_of_order == 2
    # the camera's own frame numbers run backwards within a triplet: images were swapped
    seq = {("left", 0): 20, ("left", 1): 19, ("left", 2): 21, ("right", 0): 20, ("right", 1): 21, ("right", 2): 22}
    for img in _images(4, 3, device_seq=seq):
        result = asm.add(img)
    assert result is None and counters.discarded_out_of_order == 3
    assert counters.triplets_accepted == 1
    with pytest.raises(ValueError, match="expected pattern 'neg'"):
        asm.add(CapturedImage("left", "white", 13, 0, first[0].pixels))


def test_drop_oldest_queue_counts_drops_and_blocking_queue_waits():
    counters = Counters()
    q = FrameQueue(2, drop_oldest=True, counters=counters)
    for i in range(5):
        q.put(i)
    assert counters.queue_dropped == 3
    assert [q.get(timeout_s=0.1), q.get(timeout_s=0.1)] == [3, 4]
    assert q.get(timeout_s=0.01) is None
    blocking = FrameQueue(1, drop_oldest=False, counters=counters)
    blocking.put("a")
    with pytest.raises(TimeoutError, match="took no frame within 0.05 s"):
        blocking.put("b", timeout_s=0.05)
    taker = threading.Timer(0.05, lambda: blocking.get(timeout_s=1.0))
    taker.start()
    blocking.put("c", timeout_s=2.0)  # waits until the worker takes "a"
    taker.join()
    assert blocking.get(timeout_s=0.1) == "c" and counters.queue_dropped == 3
    blocking.close()
    assert blocking.get(timeout_s=1.0) is None
