"""Comparing simulator frames in the perturbation tests."""

import numpy as np


def changed_keys(frame_a: dict, frame_b: dict, float_tol: float = 1e-6) -> set[str]:
    """Keys whose values differ: strings exactly, images by more than 8 grey levels (successive resets may differ
    by a stray level in a pixel or two), float vectors by more than float_tol."""
    changed = set()
    for k in frame_a:
        a, b = frame_a[k], frame_b[k]
        if isinstance(a, str):
            same = a == b
        else:
            same = np.abs(a.astype(np.float64) - b).max() <= (8 if a.dtype == np.uint8 else float_tol)
        if not same:
            changed.add(k)
    return changed
