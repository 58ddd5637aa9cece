"""Times of recorded frames: read from file names, and two streams paired by time."""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

_LAST_NUMBER = re.compile(r"(\d+(?:\.\d+)?)(?!.*\d)")


def time_from_name(stem: str, pattern: re.Pattern | None = None) -> float | None:
    """The time a file name carries: ``pattern``'s first group, else the last number in
    the name (None when there is none).  In the name's own unit."""
    m = pattern.search(stem) if pattern is not None else _LAST_NUMBER.search(stem)
    return None if m is None else float(m.group(1))


@dataclass
class Pairing:
    """Each frame of stream a with its nearest frame of stream b within max_dt: a[i] goes
    with b[match[i]] (-1: unpaired); unpaired_b: frames of b that no frame of a took."""

    match: np.ndarray
    max_dt: float
    unpaired_b: list[int]

    @property
    def paired(self) -> np.ndarray:
        return np.flatnonzero(self.match >= 0)


def pair_streams(t_a: np.ndarray, t_b: np.ndarray, max_dt: float | None = None) -> Pairing:
    """Pair two streams that may run at different rates: each frame of a takes the frame of
    b nearest in time if it is within ``max_dt`` (default: half a's frame period), and a
    frame of b goes to the one frame of a nearest to it.  Both (N,) in time order."""
    t_a, t_b = np.asarray(t_a, np.float64), np.asarray(t_b, np.float64)
    if max_dt is None:
        max_dt = 0.5 * float(np.median(np.diff(t_a))) if len(t_a) > 1 else np.inf
    if len(t_b) == 0:
        return Pairing(np.full(len(t_a), -1), float(max_dt), [])
    j = np.clip(np.searchsorted(t_b, t_a), 1, max(len(t_b) - 1, 1))
    candidates = np.stack([j - 1, np.minimum(j, len(t_b) - 1)], 1)
    dt = np.abs(t_b[candidates] - t_a[:, None])
    best = candidates[np.arange(len(t_a)), dt.argmin(1)]
    dist = dt.min(1)
    match = np.where(dist <= max_dt, best, -1)
    for k in np.unique(match[match >= 0]):
        rows = np.flatnonzero(match == k)
        if len(rows) > 1:
            keep = rows[np.argmin(dist[rows])]
            match[rows[rows != keep]] = -1
    used = set(match[match >= 0].tolist())
    return Pairing(match, float(max_dt), [k for k in range(len(t_b)) if k not in used])
