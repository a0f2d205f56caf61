"""Plane geometry that the data, the metrics and the training targets share (numpy)."""

from __future__ import annotations

import numpy as np

from drivemamba.core.vocabulary import MAP_POINTS


def resample_polyline(points: np.ndarray, num_points: int = MAP_POINTS) -> np.ndarray:
    """``num_points`` points [num_points, 2] evenly spaced by arc length along a polyline [P, 2]
    (the ends kept; a polyline of no length repeats its first point)."""
    points = np.asarray(points, np.float64)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    if arc[-1] <= 0:
        return np.repeat(points[:1], num_points, axis=0)
    s = np.linspace(0.0, arc[-1], num_points)
    return np.stack([np.interp(s, arc, points[:, 0]), np.interp(s, arc, points[:, 1])], axis=-1)
