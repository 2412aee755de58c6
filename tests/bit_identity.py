"""Renders compared bit for bit, for tests whose truth is the same render by another code path
(pinned staging against plain copies, row spans against single centres, the BLAS limit against
threaded BLAS): those paths must draw the same fragments and sum them in the same order, so
every float32 must match exactly, not within a tolerance that could hide a lost fragment."""

import numpy as np

OUTPUTS = ("line_integral", "intensity", "path_length")  # every kind of array the projector returns


def assert_bit_identical(got, want):
    """``got`` and ``want`` (output name -> float32 array) have the same outputs, bit for bit."""
    assert got.keys() == want.keys()
    for key in want:
        np.testing.assert_array_equal(got[key].view(np.uint32), want[key].view(np.uint32), err_msg=key)
