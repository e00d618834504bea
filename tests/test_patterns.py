"""Projected patterns follow the ideal model: pos + neg = white (+ black), pi-shifted, vertical."""
import numpy as np
import pytest

from fringescan.core.patterns import fringe_phase, inverse_response_lut, pattern_image


@pytest.mark.parametrize("period", [4.0, 9.5, 30.0])
def test_fringes_are_vertical_and_pi_shifted(period):
    size = (200, 30)
    pos, neg, white = (pattern_image(n, size, period).astype(float) for n in ("pos", "neg", "white"))
    assert pos.shape == (30, 200) and np.all(pos == pos[0]) and np.all(white == 255)
    np.testing.assert_allclose(pos + neg, 255, atol=1)
    s = np.sin(fringe_phase(200, period))
    np.testing.assert_allclose((pos[0] - neg[0]) / 255, s, atol=1 / 255 + 1e-9)


def test_precompensation_inverts_a_gamma_response():
    resp = np.linspace(0, 1, 256) ** 2.2
    inv = inverse_response_lut(resp)
    emitted = resp[inv[np.arange(256)]]
    # gamma 2.2 is steep near black: an 8-bit command cannot do better than one step there
    assert np.max(np.abs(emitted[64:] - np.arange(64, 256) / 255)) < 0.006


def test_bad_arguments():
    with pytest.raises(ValueError, match="pattern must be"):
        pattern_image("grey", (10, 10), 8)
    with pytest.raises(ValueError, match="period_px"):
        pattern_image("pos", (10, 10), 0)
