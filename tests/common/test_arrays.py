"""unique_rows against np.unique."""

import numpy as np

from ulfloc_ns.common.arrays import unique_rows


def test_unique_rows_equals_numpys():
    rng = np.random.default_rng(0)
    pixels = rng.uniform(0, 640, (300, 2)).round(1)
    cases = [np.concatenate([pixels[rng.integers(0, 300, 1000)], rng.integers(0, 5, (1000, 1))], 1),
             rng.integers(0, 3, (50, 3)), np.array([[0.0, 1.0], [-0.0, 1.0]]), np.zeros((0, 2))]
    for a in cases:
        ours = unique_rows(a)
        theirs = np.unique(a, axis=0, return_index=True, return_inverse=True, return_counts=True)
        for x, y in zip(ours, theirs):
            assert np.array_equal(x, np.asarray(y).reshape(x.shape))
