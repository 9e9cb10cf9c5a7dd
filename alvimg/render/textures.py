"""Procedural textures, made by our own code from a seeded generator (no third-party images).

Every function takes a ``numpy.random.Generator`` and a size ``(h, w)`` in texels and returns an
RGB image ``(h, w, 3)`` of dtype uint8. Nothing is tiled: two calls with different generator
states give different images, which keeps SIFT descriptors from matching the wrong surface.
Texture row 0 is the *top* of a surface (UV v = 1), as in OBJ/glTF images.
"""

from __future__ import annotations

import cv2
import numpy as np

_SYLLABLES = (
    "ka to mi ra ne so lu vi da pe ro ti na be fu go ha ki lo ma nu pa re sa te va zo "
    "qui ster blan mor del tran vor gri phen"
).split()
_FONTS = (
    cv2.FONT_HERSHEY_SIMPLEX,
    cv2.FONT_HERSHEY_DUPLEX,
    cv2.FONT_HERSHEY_COMPLEX,
    cv2.FONT_HERSHEY_TRIPLEX,
    cv2.FONT_HERSHEY_PLAIN,
)


def _rgb(color) -> tuple[int, int, int]:
    # min/max, not np.clip: the same integers without numpy's per-scalar overhead (this runs
    # ~20k times per office).
    return tuple(int(min(max(c, 0), 255)) for c in color)


def random_word(rng: np.random.Generator, lo: int = 1, hi: int = 4) -> str:
    return "".join(rng.choice(_SYLLABLES, size=int(rng.integers(lo, hi + 1))))


def random_color(rng: np.random.Generator, lo: float = 30, hi: float = 230) -> np.ndarray:
    return rng.uniform(lo, hi, 3)


def value_noise(rng: np.random.Generator, h: int, w: int, cell: float) -> np.ndarray:
    """Smooth noise ``(h, w)`` in [-1, 1] with features about ``cell`` texels across."""
    gh, gw = max(2, int(np.ceil(h / cell)) + 1), max(2, int(np.ceil(w / cell)) + 1)
    grid = rng.uniform(-1.0, 1.0, (gh, gw)).astype(np.float32)
    return cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)


def fractal_noise(rng: np.random.Generator, h: int, w: int, cell: float, octaves: int = 4):
    """Sum of value-noise octaves ``(h, w)``, roughly in [-1, 1]."""
    out = np.zeros((h, w), np.float32)
    amp, total = 1.0, 0.0
    for _ in range(octaves):
        out += amp * value_noise(rng, h, w, max(cell, 1.5))
        total += amp
        amp *= 0.55
        cell /= 2.0
    return out / total


def _tint(gray: np.ndarray, color) -> np.ndarray:
    """Multiply a gray image ``(h, w)`` around 1 by an RGB colour; returns uint8 ``(h, w, 3)``."""
    return np.clip(gray[..., None] * np.asarray(color, np.float32), 0, 255).astype(np.uint8)


def _scatter_shapes(rng, img: np.ndarray, n: int, size_lo: float, size_hi: float, palette):
    """Draw ``n`` random filled shapes and strokes (anti-aliased) on ``img`` in place."""
    h, w = img.shape[:2]
    for _ in range(n):
        color = _rgb(palette[int(rng.integers(len(palette)))] + rng.normal(0, 18, 3))
        cx, cy = int(rng.integers(0, w)), int(rng.integers(0, h))
        size = int(max(1, rng.uniform(size_lo, size_hi)))
        kind = rng.integers(5)
        if kind == 0:
            cv2.circle(img, (cx, cy), size, color, -1, cv2.LINE_AA)
        elif kind == 1:
            axes = (size, max(1, int(size * rng.uniform(0.2, 0.9))))
            cv2.ellipse(img, (cx, cy), axes, rng.uniform(0, 180), 0, 360, color, -1, cv2.LINE_AA)
        elif kind == 2:
            dx, dy = int(size * rng.uniform(0.3, 1.5)), int(size * rng.uniform(0.3, 1.5))
            cv2.rectangle(img, (cx - dx, cy - dy), (cx + dx, cy + dy), color, -1, cv2.LINE_AA)
        elif kind == 3:
            ang = rng.uniform(0, np.pi)
            p2 = (int(cx + 2 * size * np.cos(ang)), int(cy + 2 * size * np.sin(ang)))
            cv2.line(img, (cx, cy), p2, color, max(1, size // 4), cv2.LINE_AA)
        else:
            pts = np.array(
                [
                    [cx + size * np.cos(a), cy + size * np.sin(a)]
                    for a in rng.uniform(0, 2 * np.pi, 3)
                ],
                np.int32,
            )
            cv2.fillPoly(img, [pts], color, cv2.LINE_AA)


def _text(img, rng, text, org, height_px, color, thickness=None, font=None):
    font = _FONTS[int(rng.integers(len(_FONTS)))] if font is None else font
    base = cv2.getTextSize("Hg", font, 1.0, 1)[0][1]
    scale = max(0.2, height_px / max(base, 1))
    thick = max(1, int(round(height_px / 12))) if thickness is None else thickness
    cv2.putText(img, text, (int(org[0]), int(org[1])), font, scale, _rgb(color), thick, cv2.LINE_AA)


# --------------------------------------------------------------------------------------------
# Surfaces
# --------------------------------------------------------------------------------------------
def wallpaper(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A painted wall with a non-repeating print of scattered shapes of many sizes."""
    base = random_color(rng, 150, 235)
    gray = 1.0 + 0.08 * fractal_noise(rng, h, w, cell=max(h, w) / 6)
    img = _tint(gray, base)
    palette = [base * rng.uniform(0.3, 0.8) for _ in range(3)] + [
        random_color(rng) for _ in range(3)
    ]
    area = h * w
    _scatter_shapes(rng, img, int(area / 900), 2, 9, palette)
    _scatter_shapes(rng, img, int(area / 9000), 8, 22, palette)
    return _add_grain(rng, img, 6)


def wood(rng: np.random.Generator, h: int, w: int, grain_along_u: bool = True) -> np.ndarray:
    """Wood: warped growth rings along one axis, knots and fine fibres."""
    hh, ww = (h, w) if grain_along_u else (w, h)
    y = np.arange(hh, dtype=np.float32)[:, None]
    warp = 25.0 * fractal_noise(rng, hh, ww, cell=max(hh, ww) / 3, octaves=3)
    period = rng.uniform(6, 14)
    rings = np.sin(2 * np.pi * (y + warp) / period)
    fibres = fractal_noise(rng, hh, ww, cell=3, octaves=2)
    gray = 0.85 + 0.12 * rings + 0.06 * fibres
    for _ in range(int(rng.integers(1, 4 + hh * ww // 40000))):
        cx, cy, r = rng.uniform(0, ww), rng.uniform(0, hh), rng.uniform(3, 10)
        # A knot: a dark elliptical spot, computed only in its own window.
        x0, x1 = int(max(0, cx - 6 * r)), int(min(ww, cx + 6 * r + 1))
        y0, y1 = int(max(0, cy - 3 * r)), int(min(hh, cy + 3 * r + 1))
        yy, xx = np.ogrid[y0:y1, x0:x1]
        d = np.hypot((xx - cx) / 2.5, yy - cy)
        gray[y0:y1, x0:x1] -= 0.35 * np.exp(-((d / r) ** 2))
    if not grain_along_u:
        gray = gray.T
    base = np.array([rng.uniform(120, 190), rng.uniform(75, 125), rng.uniform(35, 70)])
    return _add_grain(rng, _tint(gray, base), 4)


def carpet(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Carpet: coloured fleck noise over a blotchy pattern, with a few stains."""
    base = random_color(rng, 60, 150)
    gray = (
        1.0
        + 0.15 * fractal_noise(rng, h, w, cell=max(h, w) / 8)
        + 0.25 * fractal_noise(rng, h, w, cell=2.0, octaves=1)
    )
    img = _tint(gray, base)
    palette = [random_color(rng, 40, 220) for _ in range(5)]
    _scatter_shapes(rng, img, int(h * w / 500), 1, 4, palette)
    _scatter_shapes(rng, img, int(h * w / 20000), 6, 18, [base * 0.6, base * 1.3])
    return _add_grain(rng, img, 10)


def ceiling_tiles(rng: np.random.Generator, h: int, w: int, tile_px: int) -> np.ndarray:
    """Acoustic ceiling tiles: per-tile shade, perforation dots, grid lines and stains."""
    gray = np.ones((h, w), np.float32)
    ny, nx = int(np.ceil(h / tile_px)), int(np.ceil(w / tile_px))
    shade = rng.uniform(0.9, 1.05, (ny, nx)).astype(np.float32)
    gray *= np.kron(shade, np.ones((tile_px, tile_px), np.float32))[:h, :w]
    gray += 0.05 * fractal_noise(rng, h, w, cell=tile_px / 2)
    img = _tint(gray, rng.uniform(200, 235, 3))
    n_dots = int(h * w / 60)
    xs, ys = rng.integers(0, w, n_dots), rng.integers(0, h, n_dots)
    img[ys, xs] = (img[ys, xs] * 0.6).astype(np.uint8)
    for k in range(0, h, tile_px):
        cv2.line(img, (0, k), (w, k), (150, 150, 150), 2)
    for k in range(0, w, tile_px):
        cv2.line(img, (k, 0), (k, h), (150, 150, 150), 2)
    _scatter_shapes(rng, img, int(h * w / 15000) + 3, 4, 14, [np.array([170, 150, 110])])
    return img


def metal(rng: np.random.Generator, h: int, w: int, drawers: int = 0) -> np.ndarray:
    """Painted metal (cabinets) with brushed noise, drawer seams, handles and labels."""
    base = random_color(rng, 90, 210)
    gray = (
        1.0
        + 0.05 * fractal_noise(rng, h, w, cell=max(h, w) / 4)
        + 0.04 * fractal_noise(rng, h, w, cell=2, octaves=1)
    )
    img = _tint(gray, base)
    for k in range(drawers):
        y0 = int(k * h / drawers)
        cv2.line(img, (0, y0), (w, y0), _rgb(base * 0.4), 2, cv2.LINE_AA)
        cy = int(y0 + h / drawers * 0.25)
        cv2.rectangle(img, (int(w * 0.4), cy - 3), (int(w * 0.6), cy + 3), (60, 60, 60), -1)
        lab = (int(w * 0.2), cy - int(h / drawers * 0.1))
        cv2.rectangle(
            img,
            lab,
            (lab[0] + int(w * 0.14), lab[1] + int(h / drawers * 0.12)),
            (240, 240, 225),
            -1,
        )
        _text(
            img,
            rng,
            random_word(rng, 1, 2)[:6].upper(),
            (lab[0] + 2, lab[1] + int(h / drawers * 0.1)),
            h / drawers * 0.08,
            (20, 20, 20),
            1,
        )
    _scatter_shapes(rng, img, int(h * w / 4000) + 2, 1, 5, [base * 0.5, base * 1.2])
    return img


def fabric(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Woven upholstery: a fine weave with a seeded coloured pattern on top."""
    base = random_color(rng, 30, 160)
    yy, xx = np.mgrid[:h, :w].astype(np.float32)
    weave = 0.08 * np.sin(xx * rng.uniform(1.2, 2.0)) * np.sin(yy * rng.uniform(1.2, 2.0))
    gray = 1.0 + weave + 0.15 * fractal_noise(rng, h, w, cell=max(h, w) / 5)
    img = _tint(gray, base)
    _scatter_shapes(
        rng, img, int(h * w / 1500) + 3, 2, 8, [base * 0.5, base * 1.5, random_color(rng)]
    )
    return img


def book_spines(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A row of book spines of random widths, heights and colours, with vertical titles."""
    img = np.full((h, w, 3), 25, np.uint8)
    x = 0
    while x < w:
        bw = int(rng.uniform(0.05, 0.14) * h) + 2
        bh = int(h * rng.uniform(0.7, 1.0))
        color = random_color(rng, 20, 235)
        cv2.rectangle(img, (x, h - bh), (min(w, x + bw) - 1, h - 1), _rgb(color), -1)
        for _ in range(int(rng.integers(0, 3))):
            yb = int(h - bh + rng.uniform(0.05, 0.9) * bh)
            cv2.line(img, (x, yb), (x + bw - 2, yb), _rgb(255 - color), max(1, bh // 40))
        # A title written along the spine: draw horizontally, then rotate into place.
        title = random_word(rng, 2, 4).upper()
        strip = np.zeros((bw, bh, 3), np.uint8)
        strip[:] = _rgb(color)
        _text(
            strip,
            rng,
            title,
            (int(0.05 * bh), int(bw * 0.72)),
            bw * 0.55,
            255 - color if color.mean() < 128 else color * 0.2,
            1,
        )
        strip = cv2.rotate(strip, cv2.ROTATE_90_COUNTERCLOCKWISE)
        x1 = min(w, x + bw)
        img[h - bh : h, x:x1] = strip[:, : x1 - x]
        x += bw + int(rng.integers(0, 2))
    return img


def poster(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A poster: coloured background, a big title, shapes and paragraphs of text."""
    bg = random_color(rng, 40, 240)
    img = _tint(1.0 + 0.1 * fractal_noise(rng, h, w, cell=max(h, w) / 3), bg)
    fg = 255 - bg
    _scatter_shapes(
        rng,
        img,
        int(rng.integers(3, 9)),
        min(h, w) * 0.05,
        min(h, w) * 0.25,
        [random_color(rng) for _ in range(4)],
    )
    _text(img, rng, random_word(rng, 2, 3).upper(), (w * 0.06, h * 0.16), h * 0.09, fg)
    _text(img, rng, random_word(rng, 2, 4), (w * 0.06, h * 0.28), h * 0.05, fg * 0.8)
    y = h * 0.45
    while y < h * 0.95:
        words = " ".join(random_word(rng, 1, 3) for _ in range(int(rng.integers(2, 5))))
        _text(img, rng, words, (w * 0.06, y), h * 0.03, fg * 0.7, 1)
        y += h * rng.uniform(0.045, 0.07)
    return img


def picture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A framed abstract painting: colour gradients, brush blobs and a frame."""
    c0, c1 = random_color(rng), random_color(rng)
    t = (0.5 + 0.5 * fractal_noise(rng, h, w, cell=max(h, w) / 2, octaves=3))[..., None]
    img = np.clip(c0 * (1 - t) + c1 * t, 0, 255).astype(np.uint8)
    _scatter_shapes(
        rng,
        img,
        int(rng.integers(15, 40)),
        min(h, w) * 0.02,
        min(h, w) * 0.15,
        [random_color(rng) for _ in range(5)],
    )
    frame = max(2, int(min(h, w) * 0.06))
    fc = _rgb(random_color(rng, 20, 120))
    cv2.rectangle(img, (0, 0), (w - 1, h - 1), fc, frame)
    return img


def whiteboard(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A whiteboard with hand-ish writing, boxes and arrows in a few marker colours."""
    img = _tint(1.0 + 0.02 * fractal_noise(rng, h, w, cell=max(h, w) / 3), (240, 242, 245))
    markers = [(30, 30, 30), (20, 40, 170), (170, 20, 20), (20, 120, 40)]
    y = h * 0.12
    while y < h * 0.9:
        x = w * rng.uniform(0.03, 0.3)
        color = markers[int(rng.integers(len(markers)))]
        text = " ".join(random_word(rng, 1, 3) for _ in range(int(rng.integers(1, 4))))
        _text(
            img,
            rng,
            text,
            (x, y),
            h * rng.uniform(0.04, 0.08),
            color,
            font=cv2.FONT_HERSHEY_SCRIPT_SIMPLEX,
        )
        y += h * rng.uniform(0.09, 0.16)
    for _ in range(int(rng.integers(2, 6))):
        color = markers[int(rng.integers(len(markers)))]
        p = (int(rng.uniform(0.5, 0.9) * w), int(rng.uniform(0.1, 0.8) * h))
        q = (p[0] + int(rng.uniform(0.03, 0.12) * w), p[1] + int(rng.uniform(0.05, 0.2) * h))
        cv2.rectangle(img, p, q, color, 2, cv2.LINE_AA)
        cv2.arrowedLine(img, q, (q[0] - int(0.1 * w), q[1] + int(0.05 * h)), color, 2, cv2.LINE_AA)
    cv2.rectangle(img, (0, 0), (w - 1, h - 1), (150, 150, 155), max(2, h // 40))
    return img


def window_view(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """The view through a window: sky with clouds over buildings with lit windows."""
    yy = np.linspace(0, 1, h, dtype=np.float32)[:, None, None]
    sky = (1 - yy) * np.array([120, 170, 235]) + yy * np.array([200, 220, 245])
    clouds = np.clip(fractal_noise(rng, h, w, cell=max(h, w) / 4), 0, 1)[..., None]
    img = np.clip(sky * (1 - clouds) + 250 * clouds, 0, 255).astype(np.uint8)
    x = 0
    while x < w:
        bw = int(rng.uniform(0.08, 0.3) * w)
        top = int(rng.uniform(0.3, 0.75) * h)
        color = random_color(rng, 70, 170)
        cv2.rectangle(img, (x, top), (x + bw, h), _rgb(color), -1)
        for wy in range(top + 4, h - 4, 9):
            for wx in range(x + 3, x + bw - 5, 8):
                if rng.random() < 0.6:
                    lit = rng.random() < 0.4
                    cv2.rectangle(
                        img,
                        (wx, wy),
                        (wx + 4, wy + 5),
                        (250, 230, 150) if lit else _rgb(color * 0.5),
                        -1,
                    )
        x += bw
    # Window muntins: a cross of frame bars.
    cv2.line(img, (w // 2, 0), (w // 2, h), (235, 235, 235), max(2, w // 40))
    cv2.line(img, (0, h // 2), (w, h // 2), (235, 235, 235), max(2, h // 40))
    return img


def paper_clutter(rng: np.random.Generator, h: int, w: int, base: np.ndarray) -> np.ndarray:
    """Papers, notes and a keyboard-like grid scattered over a desk texture ``base``."""
    img = base.copy()
    for _ in range(int(rng.integers(3, 8))):
        pw, ph = int(rng.uniform(0.08, 0.2) * w), int(rng.uniform(0.15, 0.4) * h)
        x0, y0 = int(rng.uniform(0, w - pw)), int(rng.uniform(0, h - ph))
        color = (250, 250, 245) if rng.random() < 0.7 else _rgb(random_color(rng, 150, 250))
        cv2.rectangle(img, (x0, y0), (x0 + pw, y0 + ph), color, -1)
        for yl in range(y0 + 6, y0 + ph - 4, 6):
            xl = x0 + 4 + int(rng.uniform(0, 0.6) * (pw - 8))
            cv2.line(img, (x0 + 4, yl), (xl, yl), (60, 60, 60), 1)
    kx, ky = int(rng.uniform(0.3, 0.6) * w), int(rng.uniform(0.05, 0.4) * h)
    kw, kh = int(0.22 * w), int(0.25 * h)
    cv2.rectangle(img, (kx, ky), (kx + kw, ky + kh), (40, 40, 45), -1)
    for i in range(1, 12):
        cv2.line(img, (kx + i * kw // 12, ky), (kx + i * kw // 12, ky + kh), (110, 110, 115), 1)
    for j in range(1, 4):
        cv2.line(img, (kx, ky + j * kh // 4), (kx + kw, ky + j * kh // 4), (110, 110, 115), 1)
    return img


def screen(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A monitor showing windows of text and a plot."""
    img = np.full((h, w, 3), _rgb(random_color(rng, 20, 90)), np.uint8)
    for _ in range(int(rng.integers(2, 4))):
        x0, y0 = int(rng.uniform(0, 0.5) * w), int(rng.uniform(0, 0.5) * h)
        x1, y1 = x0 + int(rng.uniform(0.3, 0.5) * w), y0 + int(rng.uniform(0.3, 0.5) * h)
        cv2.rectangle(img, (x0, y0), (x1, y1), (235, 235, 235), -1)
        cv2.rectangle(img, (x0, y0), (x1, y0 + max(2, h // 20)), _rgb(random_color(rng)), -1)
        for yl in range(y0 + h // 10, y1 - 2, max(3, h // 18)):
            cv2.line(
                img,
                (x0 + 3, yl),
                (x0 + int(rng.uniform(0.3, 0.95) * (x1 - x0)), yl),
                (50, 50, 50),
                1,
            )
    cv2.rectangle(img, (0, 0), (w - 1, h - 1), (15, 15, 15), max(2, h // 15))
    return img


def plain(rng: np.random.Generator, h: int, w: int, color, noise: float = 0.05) -> np.ndarray:
    """A nearly uniform colour with a little low-frequency variation."""
    return _tint(1.0 + noise * fractal_noise(rng, h, w, cell=max(h, w) / 4), color)


def facade(rng: np.random.Generator, h: int, w: int, texels_per_m: float) -> np.ndarray:
    """A building front: rendered wall, rows of framed windows, a shop sign, a door."""
    img = plain(rng, h, w, random_color(rng, 110, 220), noise=0.12)
    img = np.clip(
        img.astype(np.float32) * (1 + 0.1 * fractal_noise(rng, h, w, 12.0)[..., None]), 0, 255
    ).astype(np.uint8)
    storey = int(3.0 * texels_per_m)
    bay = int(rng.uniform(2.0, 3.5) * texels_per_m)
    win_w, win_h = int(0.45 * bay), int(0.5 * storey)
    frame = random_color(rng, 20, 240)
    for top in range(h - storey - win_h - storey // 4, 0, -storey):
        for left in range(bay // 4, w - win_w, bay):
            glass = random_color(rng, 30, 120) * np.array([0.8, 0.9, 1.1])
            cv2.rectangle(img, (left, top), (left + win_w, top + win_h), _rgb(frame), -1)
            pad = max(2, win_w // 12)
            cv2.rectangle(
                img,
                (left + pad, top + pad),
                (left + win_w - pad, top + win_h - pad),
                _rgb(glass),
                -1,
            )
            if rng.random() < 0.5:  # curtains, plants: something different in every window
                _scatter_shapes(
                    rng,
                    img[top + pad : top + win_h - pad, left + pad : left + win_w - pad],
                    3,
                    2,
                    win_w / 5,
                    [random_color(rng) for _ in range(3)],
                )
    # Ground floor: a shop front with a sign, a door.
    sign_h = int(0.6 * texels_per_m)
    sign_top = h - storey + storey // 8
    sign_l = int(rng.uniform(0.05, 0.3) * w)
    sign_r = min(w - 2, sign_l + int(rng.uniform(0.3, 0.6) * w))
    cv2.rectangle(img, (sign_l, sign_top), (sign_r, sign_top + sign_h), _rgb(frame), -1)
    _text(
        img,
        rng,
        random_word(rng, 2, 4).upper(),
        (sign_l + sign_h // 4, sign_top + int(0.8 * sign_h)),
        int(0.6 * sign_h),
        random_color(rng, 200, 255) if frame.mean() < 128 else random_color(rng, 0, 60),
    )
    door_l = int(rng.uniform(0.1, 0.8) * w)
    door_w = int(1.2 * texels_per_m)
    cv2.rectangle(
        img, (door_l, h - int(2.2 * texels_per_m)), (door_l + door_w, h), (60, 45, 35), -1
    )
    return _add_grain(rng, img, 5)


def ground(
    rng: np.random.Generator, h: int, w: int, texels_per_m: float, width_m: float, detail=1.0
):
    """Asphalt with patches, cracks and lane paint; pavement slabs along both sides.

    ``detail`` scales the patches and the slab joints (0: bare asphalt and plain paving, as
    weakly textured as a real road seen from a walking camera)."""
    gray = 1.0 + 0.18 * fractal_noise(rng, h, w, 0.6 * texels_per_m, octaves=5)
    img = _tint(gray, (92, 92, 96))
    _scatter_shapes(
        rng, img, int(detail * h * w / 2500), 2, 0.15 * texels_per_m, [np.full(3, 60.0)]
    )
    _scatter_shapes(
        rng, img, int(detail * h * w / 20000), 4, 0.4 * texels_per_m, [np.full(3, 140.0)]
    )
    pave = int((width_m / 2 - 4.0) * texels_per_m)  # 4 m of road either side of the centre
    for x0, x1 in ((0, pave), (w - pave, w)):
        slabs = _tint(1.0 + 0.1 * fractal_noise(rng, h, x1 - x0, 8.0), (170, 160, 150))
        step = max(4, int(0.6 * texels_per_m))
        joint = 1.0 - 0.4 * detail
        slabs[::step] = slabs[::step] * joint
        slabs[:, ::step] = slabs[:, ::step] * joint
        img[:, x0:x1] = slabs
    # Dashed centre-line offsets to one side: the walk along the centre would see it edge-on.
    lane = w // 2 + int(2.0 * texels_per_m)
    dash, gap = int(3 * texels_per_m), int(2 * texels_per_m)
    for y in range(int(rng.integers(0, dash + gap)), h, dash + gap):
        cv2.rectangle(
            img, (lane, y), (lane + int(0.12 * texels_per_m), y + dash), (225, 225, 215), -1
        )
    return _add_grain(rng, img, 6)


def _add_grain(rng, img: np.ndarray, sd: float) -> np.ndarray:
    grain = sd * rng.standard_normal(img.shape[:2], dtype=np.float32)[..., None]
    return np.clip(img.astype(np.float32) + grain, 0, 255).astype(np.uint8)
