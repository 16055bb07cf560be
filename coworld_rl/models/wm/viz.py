"""Image strips and GIFs of world-model predictions (Pillow only)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

BG = (255, 255, 255)
EMPTY = (235, 235, 235)


def to_hwc(frame) -> np.ndarray:
    """``(3, h, w)`` uint8 or float in [0, 1] -> ``(h, w, 3)`` uint8."""
    a = np.asarray(frame)
    if a.dtype != np.uint8:
        a = (np.clip(a, 0, 1) * 255).round().astype(np.uint8)
    return np.ascontiguousarray(a.transpose(1, 2, 0))


def strip_image(
    rows: Sequence[tuple[str, Sequence | None, Sequence]],
    title: str = "",
    scale: int = 3,
    gap: int = 4,
    label_w: int = 110,
) -> Image.Image:
    """A grid: one row per ``(label, history frames | None, future frames)``; frames ``(3, h, w)``.

    History frames fill the left columns (blank where a row has none), a wider gap, then the future.
    """
    n_hist = max(len(h) if h is not None else 0 for _, h, _ in rows)
    n_fut = max(len(f) for _, _, f in rows)
    h, w = to_hwc(rows[0][2][0]).shape[:2]
    ch, cw = h * scale, w * scale
    top = 18 if title else 4
    width = label_w + (n_hist + n_fut) * (cw + gap) + 3 * gap
    height = top + len(rows) * (ch + gap) + 14
    img = Image.new("RGB", (width, height), BG)
    draw = ImageDraw.Draw(img)
    if title:
        draw.text((4, 3), title, fill=(0, 0, 0))
    for r, (label, hist, fut) in enumerate(rows):
        y = top + r * (ch + gap)
        draw.text((4, y + ch // 2 - 6), label, fill=(0, 0, 0))
        for c in range(n_hist):
            x = label_w + c * (cw + gap)
            if hist is not None and c < len(hist):
                img.paste(Image.fromarray(to_hwc(hist[c])).resize((cw, ch), Image.NEAREST), (x, y))
            else:
                draw.rectangle([x, y, x + cw - 1, y + ch - 1], fill=EMPTY)
        for c, frame in enumerate(fut):
            x = label_w + (n_hist + c) * (cw + gap) + 3 * gap
            img.paste(Image.fromarray(to_hwc(frame)).resize((cw, ch), Image.NEAREST), (x, y))
    y = top + len(rows) * (ch + gap)
    for c in range(n_hist):
        draw.text((label_w + c * (cw + gap), y), f"{(c - n_hist + 1) * 0.5:+.1f}s", fill=(90, 90, 90))
    for c in range(n_fut):
        draw.text((label_w + (n_hist + c) * (cw + gap) + 3 * gap, y), f"+{(c + 1) * 0.5:.1f}s", fill=(90, 90, 90))
    return img


def write_gif(path: str | Path, columns: Sequence[tuple[str, Sequence]], scale: int = 3, ms: int = 400) -> Path:
    """An animated GIF with one panel per ``(label, frames (K, 3, h, w))`` column, played side by side."""
    k = max(len(f) for _, f in columns)
    h, w = to_hwc(columns[0][1][0]).shape[:2]
    ch, cw = h * scale, w * scale
    pics = []
    for t in range(k):
        img = Image.new("RGB", (len(columns) * (cw + 4), ch + 16), BG)
        draw = ImageDraw.Draw(img)
        for i, (label, frames) in enumerate(columns):
            img.paste(
                Image.fromarray(to_hwc(frames[min(t, len(frames) - 1)])).resize((cw, ch), Image.NEAREST),
                (i * (cw + 4), 16),
            )
            draw.text((i * (cw + 4) + 2, 2), f"{label} {t}", fill=(0, 0, 0))
        pics.append(img)
    path = Path(path)
    pics[0].save(path, save_all=True, append_images=pics[1:], duration=ms, loop=0)
    return path
