"""The seed's predefined morphological functions on FGT slices: ``bwareaopen``, ``bwmorph``.

Island removal (:func:`remove_small_islands`), bridging of one-pixel gaps
(:func:`bridge`) and filling of isolated holes (:func:`fill_isolated`), each per slice
with 8-connected islands; run after the skin removal and again on the other planes by
:func:`phantomgen.subject.segment.regions.volumetric_pass`.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from phantomgen.subject.segment.kernels import _inplane_structure, _last


def remove_small_islands(mask: np.ndarray, min_px: float = 5.0, *, slice_axis: int = 2):
    """Drop 8-connected groups of fewer than ``min_px`` pixels in each slice (``bwareaopen``)."""
    m = _last(mask, slice_axis)
    lab, n = ndimage.label(m, structure=_inplane_structure(2))
    if n == 0:
        return np.array(mask, dtype=bool, copy=True)
    size = np.bincount(lab[lab > 0], minlength=n + 1)  # island pixels only: fast
    keep = size >= min_px
    keep[0] = False
    return np.moveaxis(keep[lab], 2, slice_axis)


# neighbour order around a pixel, clockwise from the top-left
_RING = [(-1, -1), (-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1)]


def _bridge_lut() -> np.ndarray:
    """(256,) bool: does a pixel with this 8-neighbour pattern join >= 2 separate groups?

    Bit ``k`` of the index is ``_RING[k]``.  Two set neighbours are in one group if
    they are 8-adjacent to each other (without the centre).
    """
    lut = np.zeros(256, dtype=bool)
    adj = [[max(abs(a[0] - b[0]), abs(a[1] - b[1])) == 1 for b in _RING] for a in _RING]
    for code in range(256):
        on = [k for k in range(8) if code >> k & 1]
        seen, groups = set(), 0
        for k in on:
            if k in seen:
                continue
            groups += 1
            stack = [k]
            while stack:
                a = stack.pop()
                if a in seen:
                    continue
                seen.add(a)
                stack.extend(b for b in on if adj[a][b] and b not in seen)
        lut[code] = groups >= 2
    return lut


_BRIDGE = _bridge_lut()


def _ring_code(m: np.ndarray) -> np.ndarray:
    """(n0, n1, n2) uint8 code of the 8 in-plane neighbours (slice axis last, zero outside)."""
    p = np.pad(np.asarray(m, dtype=bool), ((1, 1), (1, 1), (0, 0))).view(np.uint8)
    n0, n1 = m.shape[:2]
    code = np.zeros(m.shape, dtype=np.uint8)
    tmp = np.empty(m.shape, dtype=np.uint8)
    for k, (di, dj) in enumerate(_RING):  # the 8 neighbours, one bit each
        np.left_shift(p[1 + di : 1 + di + n0, 1 + dj : 1 + dj + n1, :], k, out=tmp)
        code |= tmp
    return code


def bridge(mask: np.ndarray, *, slice_axis: int = 2) -> np.ndarray:
    """MATLAB ``bwmorph(bw, 'bridge')`` per slice: set 0 pixels whose set neighbours form
    two or more groups not connected to each other (a one-pixel gap between islands)."""
    m = _last(np.asarray(mask, dtype=bool), slice_axis)
    out = m | _BRIDGE[_ring_code(m)]
    return np.moveaxis(out, 2, slice_axis)


def fill_isolated(mask: np.ndarray, *, slice_axis: int = 2) -> np.ndarray:
    """MATLAB ``bwmorph(bw, 'fill')`` per slice: set 0 pixels whose 4 neighbours are all 1."""
    m = _last(np.asarray(mask, dtype=bool), slice_axis)
    p = np.pad(m, ((1, 1), (1, 1), (0, 0)))
    four = p[:-2, 1:-1] & p[2:, 1:-1] & p[1:-1, :-2] & p[1:-1, 2:]
    return np.moveaxis(m | four, 2, slice_axis)


def _bridge_reference(m2d: np.ndarray) -> np.ndarray:
    """Slow reference for :func:`bridge` on one 2D slice (tests only)."""
    n0, n1 = m2d.shape
    out = m2d.copy()
    for i in range(n0):
        for j in range(n1):
            if m2d[i, j]:
                continue
            on = []
            for di, dj in _RING:
                ii, jj = i + di, j + dj
                if 0 <= ii < n0 and 0 <= jj < n1 and m2d[ii, jj]:
                    on.append((di, dj))
            # groups among the set neighbours, 8-adjacency without the centre
            groups, seen = 0, set()
            for a in on:
                if a in seen:
                    continue
                groups += 1
                stack = [a]
                while stack:
                    c = stack.pop()
                    if c in seen:
                        continue
                    seen.add(c)
                    stack += [
                        b
                        for b in on
                        if b not in seen and max(abs(b[0] - c[0]), abs(b[1] - c[1])) == 1
                    ]
            out[i, j] = groups >= 2
    return out
