"""The previews' display window in memory bounded by the detector (issue 13, item 8).

``PreviewWindow`` keeps a fixed-size, order-independent sample; its window is held to the
exact percentiles of all values (numpy on the whole stack) within the bound its docstring
states, and a files-only sweep's peak memory must not grow with the number of views.
"""

from __future__ import annotations

import math
import tracemalloc

import numpy as np
import pytest

from analytic import circular_geometry, cube_scene_dict
from xray_projector.compute import load_scene
from xray_projector.compute.io import output
from xray_projector.compute.io.output import PreviewWindow, robust_window
from xray_projector.compute.opencl.device import choose_device
from xray_projector.compute.opencl.projector import Projector
from xray_projector.compute.sweeps import local
from xray_projector.compute.sweeps.local import render_sweep

LOW, HIGH = 0.5, 99.5


def stack(views=300, shape=(64, 64), seed=1) -> np.ndarray:
    """Views of a skewed distribution (gamma), some NaN and infinite values."""
    rng = np.random.default_rng(seed)
    images = rng.gamma(2.0, 1.5, size=(views, *shape)).astype(np.float32)
    images[:, 0, :4] = np.nan
    images[:, 1, :2] = np.inf
    return images


def exact_percentile(images: np.ndarray, percent: float) -> float:
    values = images[np.isfinite(images)].astype(np.float64)
    return float(np.percentile(values, min(100.0, max(0.0, percent))))


def test_window_is_exact_when_the_values_fit_the_sample():
    images = stack(views=20, shape=(32, 32))
    assert robust_window(images) == (exact_percentile(images, LOW), exact_percentile(images, HIGH))


@pytest.mark.parametrize("capacity", [1 << 12, 1 << 16])
def test_sampled_window_lies_within_the_stated_rank_bound(capacity):
    images = stack()
    window = PreviewWindow(capacity)
    for view, image in enumerate(images):
        window.add(view, image)
    lo, hi = window.window(LOW, HIGH)
    for got, p in ((lo, LOW / 100), (hi, HIGH / 100)):
        bound = 6 * math.sqrt(p * (1 - p) / capacity)  # six standard deviations of the rank
        assert exact_percentile(images, 100 * (p - bound)) <= got <= exact_percentile(images, 100 * (p + bound))
    assert window.values.size == capacity


def test_window_does_not_depend_on_the_order_views_arrive_in():
    images = stack(views=120)
    forward, shuffled = PreviewWindow(1 << 12), PreviewWindow(1 << 12)
    for view in range(len(images)):
        forward.add(view, images[view])
    for view in np.random.default_rng(3).permutation(len(images)):
        shuffled.add(int(view), images[view])
    assert forward.window() == shuffled.window()


MASK64 = (1 << 64) - 1


def splitmix64(x: int) -> int:
    """splitmix64's finaliser on one Python integer (the published constants)."""
    x = (x + 0x9E3779B97F4A7C15) & MASK64
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & MASK64
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & MASK64
    return x ^ (x >> 31)


def test_the_sample_is_the_values_of_smallest_key_by_the_definition():
    """Every finite value's key is splitmix64(pixel) + splitmix64(view + 2^63) modulo 2^64; the
    sample holds the values of the capacity smallest keys. Half the views have keys that wrap
    round 2^64 within the sampled interval (a view offset below the threshold)."""
    images = stack(views=40, shape=(16, 16), seed=4)
    offset = {v: splitmix64(v | 1 << 63) for v in range(20000)}
    wraps = [offset[v] < (1 << 64) // 100 for v in range(20000)]
    views = [v for v in range(20000) if wraps[v]][:20] + [v for v in range(20000) if not wraps[v]][:20]
    window = PreviewWindow(500)
    for view, image in zip(views, images):
        window.add(view, image)
    window.window()  # merges what is pending
    keyed = sorted(((splitmix64(pixel) + offset[view]) & MASK64, float(value))
                   for view, image in zip(views, images)
                   for pixel, value in enumerate(image.reshape(-1)) if math.isfinite(value))[:500]
    order = np.argsort(window.keys)
    assert [int(k) for k in window.keys[order]] == [k for k, _ in keyed]
    assert list(window.values[order]) == [v for _, v in keyed]
    finite = images[np.isfinite(images)]
    assert (window.lowest, window.highest) == (float(finite.min()), float(finite.max()))


def test_degenerate_images_still_give_a_window():
    assert robust_window(np.full((8, 8), np.nan)) == (0.0, 1.0)
    assert robust_window(np.full((8, 8), 2.5)) == (2.5, 3.5)
    spike = np.zeros((3, 40, 40))
    spike[1, 5, 5] = 7.0  # percentiles coincide: the exact extremes
    assert robust_window(spike) == (0.0, 7.0)


def peak_sweep_bytes(projector, views: int, folder) -> int:
    scene = load_scene(cube_scene_dict(circular_geometry(detector=(128, 96), pixel_size=(1.0, 1.0), views=views)))
    tracemalloc.start()
    try:
        render_sweep(scene, [projector], out_dir=folder, return_arrays=False, chunk_views=2)
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_a_files_only_sweep_does_not_grow_with_the_views(tmp_path, monkeypatch):
    """16 and 64 views of 128x96 pixels in chunks of 2, with a 16384-value sample (full at
    16 views) and previewed images kept up to 8 views' worth: before, the preview channel of
    every view was kept (49 kB a view, 2.4 MB more at 64 views)."""
    monkeypatch.setattr(output, "WINDOW_SAMPLES", 1 << 14)
    monkeypatch.setattr(local, "PREVIEW_MEMORY_BYTES", 8 * 128 * 96 * 4)
    projector = Projector(device=choose_device())
    peak_sweep_bytes(projector, 4, tmp_path / "warm")  # compile and cache outside the measurement
    few = min(peak_sweep_bytes(projector, 16, tmp_path / f"few{k}") for k in range(2))
    many = min(peak_sweep_bytes(projector, 64, tmp_path / f"many{k}") for k in range(2))
    # A few hundred bytes a view remain (chunk plans, futures, matrices, the geometry document) and
    # the writer threads' and garbage collector's timing moves a single peak by up to ten views'
    # worth (-18 to +498 kB measured between 16 and 64 views): the least of two runs each, held to
    # fifteen views' worth, under a third of the old growth.
    assert many - few < 128 * 96 * 4 * 15, (few, many)
