"""Checking a figure by what it shows, not by its bytes.

    img = read_png(path)                       # (H, W, 3) float32 in [0, 1], on white
    boxes = axes_boxes(img)                    # the plot frames, top to bottom
    check_figure(path, panels=[["C0", "k"], ["C3"], ["C2"], ["C4"]])

:func:`check_figure` asserts, for a matplotlib figure of stacked panels (``server.analysis.plotting``'s
four-panel figure): one frame per expected panel; in each, the expected trace colours drawn,
spread over most of the panel's width (a trace squeezed into a corner, e.g. by a wrong x
range, fails); several distinct trace colours in the figure; a title above the first panel;
and nothing touching the image border (nothing clipped by the canvas).  Failures say what was
measured.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

#: matplotlib's default colour cycle (tab10) and the fixed colours server.analysis.plotting uses
COLOURS: dict[str, tuple[float, float, float]] = {
    name: tuple(int(h[i:i + 2], 16) / 255 for i in (1, 3, 5))  # type: ignore[misc]
    for name, h in {
        "C0": "#1f77b4", "C1": "#ff7f0e", "C2": "#2ca02c", "C3": "#d62728", "C4": "#9467bd",
        "C5": "#8c564b", "C6": "#e377c2", "C7": "#7f7f7f", "C8": "#bcbd22", "C9": "#17becf",
        "k": "#000000", "orange": "#ffa500",
    }.items()
}
TRACE_COLOURS = ("C0", "C1", "C2", "C3", "C4", "C5", "C6", "C8", "C9")
"""The saturated cycle colours (C7 is grey, hard to tell from anti-aliased black)."""


def read_png(path: str | Path) -> np.ndarray:
    """Decode a PNG (matplotlib.image.imread) into an (H, W, 3) float32 array in [0, 1],
    transparent pixels composited over white.  Asserts the file is a PNG."""
    import matplotlib.image as mpimg

    path = Path(path)
    head = path.read_bytes()[:8]
    assert head == PNG_MAGIC, f"{path}: not a PNG (starts with {head!r})"
    img = np.asarray(mpimg.imread(str(path)), dtype=np.float32)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    if img.shape[2] == 4:
        alpha = img[:, :, 3:4]
        img = img[:, :, :3] * alpha + (1.0 - alpha)
    return img[:, :, :3]


def colour_mask(img: np.ndarray, colour: str | Sequence[float], tol: float = 0.1) -> np.ndarray:
    """Pixels within ``tol`` (each channel, 0..1) of ``colour`` (a :data:`COLOURS` name or RGB)."""
    rgb = np.asarray(COLOURS[colour] if isinstance(colour, str) else colour, dtype=np.float32)
    return np.abs(img - rgb).max(axis=-1) <= tol


def trace_mask(img: np.ndarray, colour: str | Sequence[float], *, min_cover: float = 0.55,
               tol: float = 0.06) -> np.ndarray:
    """Pixels a thin line of ``colour`` covers by at least ``min_cover`` on a white
    background: an anti-aliased line one pixel wide, drawn between two pixel rows, leaves each
    of them a blend ``a·colour + (1 − a)·white`` rather than the colour itself."""
    rgb = np.asarray(COLOURS[colour] if isinstance(colour, str) else colour, dtype=np.float32)
    depth = 1.0 - rgb
    ch = int(np.argmax(depth))  # the channel the colour darkens most
    cover = (1.0 - img[..., ch]) / depth[ch]
    blend = cover[..., None] * rgb + (1.0 - cover[..., None])
    return (cover >= min_cover) & (cover <= 1.0 + tol) & (np.abs(img - blend).max(axis=-1) <= tol)


def ink_mask(img: np.ndarray, level: float = 0.75) -> np.ndarray:
    """Pixels drawn with something darker or more saturated than light fills (grid lines,
    shaded windows and backgrounds stay below it): some channel under ``level``."""
    return img.min(axis=2) < level


@dataclass(frozen=True)
class Box:
    """A plot frame: rows ``top``/``bottom`` and columns ``left``/``right`` of its spines, px."""

    top: int
    bottom: int
    left: int
    right: int

    def inner(self, img: np.ndarray, margin: int = 4) -> np.ndarray:
        """The pixels inside the frame, ``margin`` px away from the spines."""
        return img[self.top + margin:self.bottom - margin + 1, self.left + margin:self.right - margin + 1]

    @property
    def width(self) -> int:
        return self.right - self.left


def _runs(indices: np.ndarray) -> list[tuple[int, int]]:
    """Consecutive runs of sorted indices, as (first, last)."""
    runs: list[tuple[int, int]] = []
    for i in indices.tolist():
        if runs and i == runs[-1][1] + 1:
            runs[-1] = (runs[-1][0], i)
        else:
            runs.append((i, i))
    return runs


def axes_boxes(img: np.ndarray, *, min_span: float = 0.5, dark: float = 0.3) -> list[Box]:
    """The rectangular plot frames of a figure, top to bottom: pairs of dark horizontal
    lines (spines) at least ``min_span`` of the image wide, joined by dark vertical lines at
    both ends."""
    d = img.max(axis=2) < dark
    lines = _runs(np.nonzero(d.mean(axis=1) >= min_span)[0])
    boxes: list[Box] = []
    used: set[int] = set()
    for i, (_t0, t1) in enumerate(lines):
        if i in used:
            continue
        # the spine is the longest dark run of the line (tick labels may share its row)
        left, right = max(_runs(np.nonzero(d[t1])[0]), key=lambda r: r[1] - r[0])
        for j in range(i + 1, len(lines)):
            b0, _ = lines[j]
            if b0 - t1 < 10:
                continue
            # a frame: the left and right columns are dark all the way between the two lines
            if d[t1:b0, left].mean() > 0.95 and d[t1:b0, right].mean() > 0.95:
                boxes.append(Box(t1, b0, left, right))
                used.add(j)
                break
    return boxes


def trace_extent(region: np.ndarray, colour: str) -> tuple[int, float]:
    """(pixels of a ``colour`` line in ``region`` (:func:`trace_mask`), the fraction of the
    region's width between the leftmost and rightmost of them)."""
    m = trace_mask(region, colour)
    cols = np.nonzero(m.any(axis=0))[0]
    extent = float(cols.max() - cols.min() + 1) / region.shape[1] if cols.size else 0.0
    return int(m.sum()), extent


def check_figure(path: str | Path, *, panels: Sequence[Sequence[str | tuple[str, float]]],
                 min_pixels: int = 150, min_extent: float = 0.7, min_colours: int = 3, title: bool = True,
                 min_size_px: tuple[int, int] = (600, 600)) -> dict[str, object]:
    """Assert that the PNG ``path`` shows ``len(panels)`` stacked plot frames, each with the
    traces of ``panels[i]`` (:data:`COLOURS` names, or ``(name, extent)`` for a trace partly
    hidden, e.g. under another or a legend): at least ``min_pixels`` pixels of each colour,
    spread over at least ``min_extent`` (or its own ``extent``) of the frame's inner width; at
    least ``min_colours`` distinct trace colours in the figure; (``title``) ink above the first
    frame; and a blank image border (nothing clipped, the title included).  Returns what was
    measured."""
    img = read_png(path)
    h, w = img.shape[:2]
    assert w >= min_size_px[0] and h >= min_size_px[1], f"{path}: only {w}x{h} px"
    boxes = axes_boxes(img)
    assert len(boxes) == len(panels), (
        f"{path}: {len(boxes)} plot frames found, {len(panels)} expected: {boxes}")
    found: list[dict[str, tuple[int, float]]] = []
    for k, (box, want) in enumerate(zip(boxes, panels)):
        region = box.inner(img)
        need = dict((c, min_extent) if isinstance(c, str) else c for c in want)
        seen = {c: trace_extent(region, c) for c in need}
        found.append(seen)
        for c, (n, extent) in seen.items():
            assert n >= min_pixels, f"{path}: panel {k}: {n} pixels of {c} (want >= {min_pixels}); seen {seen}"
            assert extent >= need[c], (
                f"{path}: panel {k}: {c} spans {extent:.0%} of the width (want >= {need[c]:.0%}); seen {seen}")
    tinted = img[img.max(axis=2) - img.min(axis=2) > 0.1]  # the coloured pixels, (N, 3): fewer to test
    colours = sorted(c for c in TRACE_COLOURS if trace_mask(tinted, c).sum() >= min_pixels)
    assert len(colours) >= min_colours, f"{path}: trace colours {colours}, want >= {min_colours}"
    ink = ink_mask(img)
    border = np.concatenate([ink[:2].ravel(), ink[-2:].ravel(), ink[:, :2].ravel(), ink[:, -2:].ravel()])
    assert not border.any(), f"{path}: {int(border.sum())} drawn pixels on the image border (clipped)"
    title_rows = 0
    if title:
        title_rows = int(ink[: boxes[0].top - 2].any(axis=1).sum())
        assert title_rows >= 8, f"{path}: no title above the first panel ({title_rows} rows with ink)"
    return {"size": (w, h), "boxes": boxes, "panels": found, "colours": colours, "title_rows": title_rows}


def shaded_columns(region: np.ndarray, colour: str = "orange", alpha: float = 0.12,
                   tol: float = 0.02, min_rows: float = 0.3) -> np.ndarray:
    """Columns of ``region`` shaded by a light fill of ``colour`` at ``alpha`` over white
    (``axvspan(..., alpha=alpha)``): at least ``min_rows`` of their pixels show the fill (the
    rest are traces and grid lines drawn over it)."""
    rgb = 1.0 - alpha * (1.0 - np.asarray(COLOURS[colour]))
    return colour_mask(region, tuple(rgb), tol).mean(axis=0) >= min_rows


def shaded_fraction(region: np.ndarray, colour: str = "orange", alpha: float = 0.12) -> float:
    """The fraction of the width of ``region`` shaded (:func:`shaded_columns`)."""
    return float(shaded_columns(region, colour, alpha).mean())


def panel_colours(path: str | Path) -> list[Mapping[str, tuple[int, float]]]:
    """For each plot frame of the PNG, top to bottom: {colour: (pixels, width fraction)}
    of every :data:`TRACE_COLOURS` colour drawn in it (at least one pixel)."""
    img = read_png(path)
    out = []
    for box in axes_boxes(img):
        region = box.inner(img)
        seen = {c: trace_extent(region, c) for c in TRACE_COLOURS}
        out.append({c: v for c, v in seen.items() if v[0]})
    return out
