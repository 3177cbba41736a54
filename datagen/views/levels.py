"""A panorama's pyramid levels and their padding: what the renderer samples, continuous over the
seam and the poles."""
from __future__ import annotations

import cv2
import numpy as np

PAD = 2  # bilinear needs one pixel around the image; one more absorbs float round-off


def pyramid_level(equi: np.ndarray, target_width: int) -> np.ndarray:
    """The panorama reduced by the largest power of two that keeps it at least target_width wide.

    Area averaging (a box filter over whole pixels for power-of-two factors) keeps the
    geometry exact: output pixel i covers input pixels [f i, f (i + 1)).
    """
    w = equi.shape[1]
    factor = 1
    while w / (2 * factor) >= target_width:
        factor *= 2
    if factor == 1:
        return equi
    lw = max(2, int(round(w / factor)))
    lw += lw & 1
    return cv2.resize(equi, (lw, lw // 2), interpolation=cv2.INTER_AREA)


def pad_panorama(img: np.ndarray, pad: int = PAD, lead: int | None = None, width: int | None = None) -> np.ndarray:
    """Pad by wrapping in longitude and across the poles.

    Output column c shows level column (c - lead) mod w (lead defaults to pad; width, the
    output width, to w + 2 pad), so a source can hold more than one turn. The row above
    row 0 is row 0 shifted by half a turn (going over the pole continues on the opposite
    meridian), likewise below the last row.
    """
    h, w = img.shape[:2]
    lead = pad if lead is None else lead
    width = w + 2 * pad if width is None else width
    assert h >= pad and width >= w + 2 * pad
    out = np.empty((h + 2 * pad, width) + img.shape[2:], img.dtype)
    mid = out[pad:pad + h]
    c = 0
    while c < width:  # whole slices, no index arrays
        j = (c - lead) % w
        n = min(w - j, width - c)
        mid[:, c:c + n] = img[:, j:j + n]
        c += n
    half = w // 2
    for k in range(pad):  # rows are w-periodic, so a half-turn shift is two slice copies
        for dst, row in ((out[pad - 1 - k], out[pad + k]), (out[pad + h + k], out[pad + h - 1 - k])):
            dst[:width - half] = row[half:]
            dst[width - half:] = row[width - w:width - w + half]
    return out
