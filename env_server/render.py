"""Pictures of one MNT field: a text grid and a PNG (Pillow).

Both read the state of one field of an :class:`~env_server.mnt_core.MNTBatch`
(the PettingZoo env's ``batch`` is one). Text legend:

* ``.`` empty, ``T`` target, ``*`` mine;
* an agent as its id (``0``-``9``, then ``a``-``z``) followed by its bearing
  (``↑ ↗ → ↘ ↓ ↙ ← ↖``, or ``^ / > \\ v / < \\`` with ``ascii_only``);
* a stopped (collided) agent as its id followed by ``X``; an agent dead on a
  mine as its id followed by ``*``; agents that reached the target have left
  the field and are listed under the grid only.
"""

from __future__ import annotations

import io

import numpy as np

from env_server.mnt_core import OUTCOME_NAMES, MNTBatch, Outcome

__all__ = ["text", "rgb_array", "png", "agent_label", "BEARING_NAMES"]

BEARING_NAMES = ("N", "NE", "E", "SE", "S", "SW", "W", "NW")
_ARROWS = "↑↗→↘↓↙←↖"
_ASCII_ARROWS = "^/>\\v/<\\"
_IDS = "0123456789abcdefghijklmnopqrstuvwxyz"


def agent_label(i: int) -> str:
    """One character naming agent ``i`` on the grid."""
    return _IDS[i] if i < len(_IDS) else "#"


def _field(batch: MNTBatch, field: int) -> dict:
    if not 0 <= field < batch.n_fields:
        raise ValueError(f"field {field} is outside 0..{batch.n_fields - 1}")
    return {
        "size": batch.config.size,
        "x": batch.x[field].tolist(),
        "y": batch.y[field].tolist(),
        "bearing": batch.bearing[field].tolist(),
        "status": batch.status[field].tolist(),
        "target": batch.target[field].tolist(),
        "mines": batch.mines[field].tolist(),
        "t": int(batch.t[field]),
        "max_steps": batch.config.max_steps,
    }


def text(batch: MNTBatch, field: int = 0, title: str | None = None, ascii_only: bool = False) -> str:
    """The field as a text grid (x to the right, y down) with one legend line per agent."""
    f = _field(batch, field)
    size, arrows = f["size"], _ASCII_ARROWS if ascii_only else _ARROWS
    grid = [[". " for _ in range(size)] for _ in range(size)]
    tx, ty = f["target"]
    grid[ty][tx] = "T "
    for mx, my in f["mines"]:
        grid[my][mx] = "* "
    for i, (x, y, b, st) in enumerate(zip(f["x"], f["y"], f["bearing"], f["status"])):
        if st == Outcome.TARGET:
            continue
        mark = {Outcome.COLLISION: "X", Outcome.MINE: "*"}.get(st, arrows[b])
        if grid[y][x][0] in _IDS:  # two agents stopped on one cell: keep the first id, mark the cell
            mark = "X"
            grid[y][x] = grid[y][x][0] + mark
            continue
        grid[y][x] = agent_label(i) + mark
    lines = []
    if title:
        lines.append(title)
    lines.append(f"step {f['t']}/{f['max_steps']}")
    lines.append("    " + " ".join(str(x % 10) for x in range(size)))
    for y in range(size):
        lines.append(f"{y:>3} " + "".join(grid[y]).rstrip())
    for i, (x, y, b, st) in enumerate(zip(f["x"], f["y"], f["bearing"], f["status"])):
        lines.append(f"agent_{i} [{agent_label(i)}] at ({x}, {y}) facing {BEARING_NAMES[b]:<2}  {OUTCOME_NAMES[st]}")
    lines.append(f"target at ({tx}, {ty}); mines at " + (", ".join(f"({mx}, {my})" for mx, my in f["mines"]) or "none"))
    return "\n".join(lines)


TARGET_FILL = (60, 170, 80)  # the target cell's green
#: Agent colours: tab10 without its green (which the target's is close to) and red (the mines' outline),
#: and two distinct from them; each at least 80 apart from the target's fill in RGB (tests/test_mnt_parallel_env.py).
PALETTE = [
    (31, 119, 180), (255, 127, 14), (148, 103, 189), (140, 86, 75), (227, 119, 194),
    (127, 127, 127), (188, 189, 34), (23, 190, 207), (57, 59, 121), (190, 0, 120),
]


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1 or no FreeType: the fixed bitmap font
        return ImageFont.load_default()


def _image(batch: MNTBatch, field: int, title: str | None, cell: int):
    from PIL import Image, ImageDraw

    f = _field(batch, field)
    size, n = f["size"], len(f["x"])
    margin, header = cell, cell + (cell if title else 0)
    legend_rows = (n + 2) // 3
    width = margin + size * cell + cell // 2
    height = header + size * cell + cell // 2 + legend_rows * (cell * 2 // 3) + cell // 2
    img = Image.new("RGB", (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(img)
    small, big = _font(max(8, cell * 2 // 5)), _font(max(9, cell // 2))

    def box(x: int, y: int, pad: int = 0) -> tuple[int, int, int, int]:
        x0, y0 = margin + x * cell, header + y * cell
        return x0 + pad, y0 + pad, x0 + cell - pad, y0 + cell - pad

    if title:
        draw.text((margin, cell // 4), f"{title}   step {f['t']}/{f['max_steps']}", fill=(0, 0, 0), font=big)
    for x in range(size):
        draw.text((margin + x * cell + cell // 2, header - cell // 2), str(x), fill=(90, 90, 90), font=small, anchor="mm")
    for y in range(size):
        draw.text((margin // 2, header + y * cell + cell // 2), str(y), fill=(90, 90, 90), font=small, anchor="mm")
    for y in range(size):
        for x in range(size):
            shade = (244, 244, 240) if (x + y) % 2 else (252, 252, 250)
            draw.rectangle(box(x, y), fill=shade, outline=(215, 215, 215))

    tx, ty = f["target"]
    draw.rectangle(box(tx, ty, cell // 8), fill=TARGET_FILL, outline=(20, 100, 40), width=2)
    draw.text(((box(tx, ty)[0] + box(tx, ty)[2]) // 2, (box(tx, ty)[1] + box(tx, ty)[3]) // 2), "T",
              fill=(255, 255, 255), font=big, anchor="mm")
    for mx, my in f["mines"]:
        draw.ellipse(box(mx, my, cell // 5), fill=(40, 40, 40), outline=(200, 30, 30), width=2)

    directions = np.array([(0, -1), (1, -1), (1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1)], dtype=float)
    for i, (x, y, b, st) in enumerate(zip(f["x"], f["y"], f["bearing"], f["status"])):
        if st == Outcome.TARGET:
            continue
        color = PALETTE[i % len(PALETTE)]
        x0, y0, x1, y1 = box(x, y)
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        if st == Outcome.MINE:
            draw.ellipse(box(x, y, cell // 6), outline=color, width=3)
        else:
            d = directions[b] / np.hypot(*directions[b])
            tip = (cx + d[0] * cell * 0.5, cy + d[1] * cell * 0.5)
            side = np.array([-d[1], d[0]]) * cell * 0.24
            back = (cx + d[0] * cell * 0.1, cy + d[1] * cell * 0.1)
            draw.polygon([tip, (back[0] + side[0], back[1] + side[1]), (back[0] - side[0], back[1] - side[1])], fill=color)
            draw.ellipse((cx - cell * 0.3, cy - cell * 0.3, cx + cell * 0.3, cy + cell * 0.3), fill=color)
        draw.text((cx, cy), agent_label(i), fill=(255, 255, 255) if st != Outcome.MINE else color, font=small, anchor="mm")
        if st == Outcome.COLLISION:
            draw.line((x0 + 3, y0 + 3, x1 - 3, y1 - 3), fill=(220, 20, 20), width=3)
            draw.line((x0 + 3, y1 - 3, x1 - 3, y0 + 3), fill=(220, 20, 20), width=3)

    top = header + size * cell + cell // 2
    col_w = (width - margin) // 3
    for i, (x, y, b, st) in enumerate(zip(f["x"], f["y"], f["bearing"], f["status"])):
        row, col = divmod(i, 3)
        pos = (margin + col * col_w, top + row * (cell * 2 // 3))
        label = f"{agent_label(i)}: ({x},{y}) {BEARING_NAMES[b]} {OUTCOME_NAMES[st]}"
        draw.text(pos, label, fill=PALETTE[i % len(PALETTE)], font=small)
    return img


def rgb_array(batch: MNTBatch, field: int = 0, title: str | None = None, cell: int = 32) -> np.ndarray:
    """The field as an (H, W, 3) uint8 picture."""
    return np.asarray(_image(batch, field, title, cell), dtype=np.uint8)


def png(batch: MNTBatch, field: int = 0, path=None, title: str | None = None, cell: int = 32) -> bytes:
    """The field as PNG bytes; also written to ``path`` when given."""
    buf = io.BytesIO()
    _image(batch, field, title, cell).save(buf, format="PNG")
    data = buf.getvalue()
    if path is not None:
        with open(path, "wb") as fh:
            fh.write(data)
    return data
