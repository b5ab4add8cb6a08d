"""Contact sheets: labelled grids of images written as PNG, for people to look at.

Text is drawn with a built-in 5x7 bitmap font (upper-case letters, digits, a little punctuation),
so no font file or drawing library is needed. Scalar maps (roughness, specular, sss, errors) are
drawn through a built-in viridis colour map with a labelled colour bar under their cell
(`ScalarMap`), so a specular map of values 0.02-0.25 is visible and its scale is stated.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import NamedTuple

import numpy as np

from hafmat_jax import schema

# 5x7 glyphs, one string of 7 rows of 5 bits per character.
_GLYPHS = {
    "A": "01110 10001 10001 11111 10001 10001 10001",
    "B": "11110 10001 10001 11110 10001 10001 11110",
    "C": "01110 10001 10000 10000 10000 10001 01110",
    "D": "11110 10001 10001 10001 10001 10001 11110",
    "E": "11111 10000 10000 11110 10000 10000 11111",
    "F": "11111 10000 10000 11110 10000 10000 10000",
    "G": "01110 10001 10000 10111 10001 10001 01111",
    "H": "10001 10001 10001 11111 10001 10001 10001",
    "I": "01110 00100 00100 00100 00100 00100 01110",
    "J": "00111 00010 00010 00010 00010 10010 01100",
    "K": "10001 10010 10100 11000 10100 10010 10001",
    "L": "10000 10000 10000 10000 10000 10000 11111",
    "M": "10001 11011 10101 10101 10001 10001 10001",
    "N": "10001 11001 10101 10011 10001 10001 10001",
    "O": "01110 10001 10001 10001 10001 10001 01110",
    "P": "11110 10001 10001 11110 10000 10000 10000",
    "Q": "01110 10001 10001 10001 10101 10010 01101",
    "R": "11110 10001 10001 11110 10100 10010 10001",
    "S": "01111 10000 10000 01110 00001 00001 11110",
    "T": "11111 00100 00100 00100 00100 00100 00100",
    "U": "10001 10001 10001 10001 10001 10001 01110",
    "V": "10001 10001 10001 10001 10001 01010 00100",
    "W": "10001 10001 10001 10101 10101 10101 01010",
    "X": "10001 10001 01010 00100 01010 10001 10001",
    "Y": "10001 10001 01010 00100 00100 00100 00100",
    "Z": "11111 00001 00010 00100 01000 10000 11111",
    "0": "01110 10001 10011 10101 11001 10001 01110",
    "1": "00100 01100 00100 00100 00100 00100 01110",
    "2": "01110 10001 00001 00010 00100 01000 11111",
    "3": "11110 00001 00001 01110 00001 00001 11110",
    "4": "00010 00110 01010 10010 11111 00010 00010",
    "5": "11111 10000 11110 00001 00001 10001 01110",
    "6": "00110 01000 10000 11110 10001 10001 01110",
    "7": "11111 00001 00010 00100 01000 01000 01000",
    "8": "01110 10001 10001 01110 10001 10001 01110",
    "9": "01110 10001 10001 01111 00001 00010 01100",
    "-": "00000 00000 00000 11111 00000 00000 00000",
    "_": "00000 00000 00000 00000 00000 00000 11111",
    ".": "00000 00000 00000 00000 00000 01100 01100",
    ":": "00000 01100 01100 00000 01100 01100 00000",
    "/": "00001 00010 00010 00100 01000 01000 10000",
    "(": "00010 00100 01000 01000 01000 00100 00010",
    ")": "01000 00100 00010 00010 00010 00100 01000",
    "+": "00000 00100 00100 11111 00100 00100 00000",
    "=": "00000 00000 11111 00000 11111 00000 00000",
    "%": "11001 11010 00010 00100 01000 01011 10011",
    ",": "00000 00000 00000 00000 01100 00100 01000",
    "|": "00100 00100 00100 00100 00100 00100 00100",
    "\u00d7": "00000 10001 01010 00100 01010 10001 00000",
    "<": "00010 00100 01000 10000 01000 00100 00010",
    ">": "01000 00100 00010 00001 00010 00100 01000",
    " ": "00000 00000 00000 00000 00000 00000 00000",
}
_FONT = {
    ch: np.array([[c == "1" for c in row] for row in rows.split()], bool)
    for ch, rows in _GLYPHS.items()
}
GLYPH_HEIGHT, GLYPH_WIDTH = 7, 5


def text_mask(text: str, scale: int = 1) -> np.ndarray:
    """A boolean [7*scale, 6*len*scale] bitmap of `text` (lower case drawn as upper case)."""
    glyphs = [_FONT.get(ch.upper(), _FONT[" "]) for ch in text]
    spaced = [np.pad(g, ((0, 0), (0, 1))) for g in glyphs] or [np.zeros((7, 1), bool)]
    bitmap = np.concatenate(spaced, axis=1)
    return np.kron(bitmap, np.ones((scale, scale), bool))


def draw_text(canvas: np.ndarray, text: str, row: int, col: int, scale: int = 1, value=1.0) -> None:
    """Draw `text` in place onto a [H, W, 3] float canvas with its top-left corner at (row, col)."""
    bitmap = text_mask(text, scale)
    h = min(bitmap.shape[0], canvas.shape[0] - row)
    w = min(bitmap.shape[1], canvas.shape[1] - col)
    if h > 0 and w > 0:
        canvas[row : row + h, col : col + w][bitmap[:h, :w]] = value


def as_rgb(image: np.ndarray) -> np.ndarray:
    """[H, W], [H, W, 1], [H, W, 3] or [H, W, 4] in [0, 1] -> [H, W, 3] float32, clipped."""
    image = np.asarray(image, np.float32)
    if image.ndim == 2:
        image = image[..., None]
    if image.shape[-1] == 1:
        image = np.repeat(image, 3, axis=-1)
    return np.clip(image[..., :3], 0.0, 1.0)


# matplotlib's viridis sampled at 17 evenly spaced points (perceptually uniform, readable in grey).
# A numeric table, four colours to a row (the formatter would give each of the 17 its own line).
VIRIDIS = np.array([
    (0.267, 0.005, 0.329), (0.282, 0.095, 0.417), (0.279, 0.175, 0.483), (0.259, 0.252, 0.525),
    (0.230, 0.322, 0.546), (0.199, 0.388, 0.555), (0.173, 0.449, 0.558), (0.149, 0.508, 0.557),
    (0.128, 0.567, 0.551), (0.121, 0.626, 0.533), (0.158, 0.684, 0.502), (0.246, 0.739, 0.452),
    (0.369, 0.789, 0.383), (0.516, 0.831, 0.294), (0.678, 0.864, 0.190), (0.846, 0.887, 0.100),
    (0.993, 0.906, 0.144),
], np.float32)  # fmt: skip

#: Stated display range of each scalar map, stored encoding: specular lives in about 0.02-0.25.
MAP_DISPLAY_RANGES = {"roughness": (0.0, 1.0), "specular": (0.0, 0.3), "sss": (0.0, 1.0)}
#: Short column labels of the five maps.
MAP_LABELS = dict(zip(schema.MAP_NAMES, ("N", "D", "R", "S", "SSS"), strict=True))
#: Linear exposure at which sheets show point-lit images (the Table 1 point light is dim; the
#: stored images are unchanged); the panel's label states it.
POINT_LIGHT_EXPOSURE = 4.0


class ScalarMap(NamedTuple):
    """A cell of one scalar per pixel, drawn in viridis over [low, high] with a colour bar.

    values: [H, W] or [H, W, C] (the mean over channels is drawn); low, high: the values drawn as
    the first and last colour (others are clipped); mask: optional [H, W(, 1)], pixels outside it
    are drawn black.
    """

    values: np.ndarray
    low: float
    high: float
    mask: np.ndarray | None = None


def colorize(values, low: float, high: float, mask=None) -> np.ndarray:
    """Scalars [H, W] (or [H, W, C], averaged) -> [H, W, 3] viridis over [low, high], clipped."""
    values = np.asarray(values, np.float32)
    if values.ndim == 3:
        values = values.mean(axis=-1)
    t = np.clip((values - low) / max(high - low, 1e-12), 0.0, 1.0) * (len(VIRIDIS) - 1)
    index = np.minimum(t.astype(np.int32), len(VIRIDIS) - 2)
    frac = (t - index)[..., None]
    rgb = VIRIDIS[index] * (1 - frac) + VIRIDIS[index + 1] * frac
    if mask is not None:
        rgb = rgb * (np.asarray(mask, np.float32).reshape(values.shape)[..., None] > 0.5)
    return rgb.astype(np.float32)


def _scalar_name(name: str) -> str | None:
    """The scalar map a file stem shows ("specular", "guidance/hm_specular" -> "specular")."""
    stem = name.rsplit("/", 1)[-1]
    return next((k for k in MAP_DISPLAY_RANGES if stem == k or stem.endswith("_" + k)), None)


def scalar_map(name: str, values, mask=None) -> ScalarMap:
    """A scalar map (roughness, specular, sss, or a prior's, e.g. "hm_specular") as a `ScalarMap`
    over its `MAP_DISPLAY_RANGES` range."""
    scalar = _scalar_name(name)
    if scalar is None:
        raise ValueError(f"{name} is not a scalar map ({', '.join(MAP_DISPLAY_RANGES)})")
    low, high = MAP_DISPLAY_RANGES[scalar]
    return ScalarMap(values, low, high, mask)


def map_cell(name: str, values, mask=None):
    """The sheet cell of a stored-encoding map: a ScalarMap for scalar maps, else the image."""
    return values if _scalar_name(name) is None else scalar_map(name, values, mask)


def map_cells(maps: Mapping[str, np.ndarray], mask=None) -> list:
    """`map_cell` of the five maps, in `schema.MAP_NAMES` order."""
    return [map_cell(name, maps[name], mask) for name in schema.MAP_NAMES]


def expose(srgb, exposure: float) -> np.ndarray:
    """An sRGB image shown `exposure` times brighter (scaled in linear light), clipped."""
    import bsdf

    linear = np.asarray(bsdf.srgb_to_linear(np.clip(np.asarray(srgb, np.float32), 0.0, 1.0)))
    return np.clip(np.asarray(bsdf.linear_to_srgb(linear * exposure)), 0.0, 1.0)


def relit_cell(name: str, srgb) -> tuple[np.ndarray, str]:
    """(image, label) of a relit panel: "relit NAME", point light shown at its stated exposure."""
    if name == "point":
        return expose(srgb, POINT_LIGHT_EXPOSURE), f"relit point \u00d7{POINT_LIGHT_EXPOSURE:g}"
    return np.asarray(srgb), f"relit {name}"


#: The longest and shortest side a sheet shows a cell at (`display_size`): a 4000 x 3000 photo's
#: cells are shrunk, a 20 x 20 one's enlarged so its labels and pixels can be read.
MAX_CELL_SIDE = 512
MIN_CELL_SIDE = 128


def display_size(
    height: int, width: int, min_side: int = MIN_CELL_SIDE, max_side: int = MAX_CELL_SIDE
) -> tuple[int, int]:
    """The size a [height, width] image is shown at on a sheet: its own when its longer side is
    within [min_side, max_side], else scaled (aspect kept) so the longer side is the nearer bound
    (an enlargement by a whole factor, so every pixel stays a sharp square)."""
    longer = max(height, width)
    if longer > max_side:
        factor = max_side / longer
        return max(1, round(height * factor)), max(1, round(width * factor))
    if longer < min_side:
        factor = -(-min_side // longer)
        return height * factor, width * factor
    return height, width


def fit_cell(image, size: tuple[int, int]) -> np.ndarray:
    """`image` [h, w(, C)] resized to `size`: area-smoothed when shrunk, pixel-repeated (nearest)
    when enlarged. [H, W, C] float32."""
    image = np.asarray(image, np.float32)
    if image.ndim == 2:
        image = image[..., None]
    if image.shape[:2] == tuple(size):
        return image
    from skimage.transform import resize  # imported only when needed: 0.3 s

    enlarge = size[0] >= image.shape[0] and size[1] >= image.shape[1]
    return resize(
        image,
        (*size, image.shape[-1]),
        order=0 if enlarge else 1,
        anti_aliasing=not enlarge,
        preserve_range=True,
    ).astype(np.float32)


def letterbox(image, height: int, width: int, background: float = 0.0) -> np.ndarray:
    """`image` [h, w, C] resized to fit [height, width] keeping its aspect, centred on a border."""
    from skimage.transform import resize

    image = as_rgb(image)
    factor = min(height / image.shape[0], width / image.shape[1])
    h, w = max(1, round(image.shape[0] * factor)), max(1, round(image.shape[1] * factor))
    out = np.full((height, width, 3), background, np.float32)
    top, left = (height - h) // 2, (width - w) // 2
    out[top : top + h, left : left + w] = resize(image, (h, w), order=1, anti_aliasing=True)
    return out


def _number(value: float) -> str:
    return f"{value:.3g}"


def colour_bar(
    width: int, scale: int, low: float, high: float, background: float = 0.12
) -> np.ndarray:
    """A [bar_height(scale), width, 3] strip: the viridis ramp, `low` and `high` written below."""
    strip = np.full((bar_height(scale), width, 3), background, np.float32)
    margin = 3 * scale  # keeps the labels of neighbouring bars apart
    inner = max(width - 2 * margin, 1)
    strip[: 4 * scale, margin : margin + inner] = colorize(
        np.linspace(low, high, inner)[None], low, high
    )
    top = 4 * scale + 2
    draw_text(strip, _number(low), top, margin, scale)
    right = _number(high)
    draw_text(strip, right, top, max(0, margin + inner - 6 * scale * len(right) + scale), scale)
    return strip


def bar_height(scale: int) -> int:
    """Height of a `colour_bar` strip."""
    return (4 + GLYPH_HEIGHT) * scale + 3


def _cell_image(cell) -> np.ndarray:
    if isinstance(cell, ScalarMap):
        return colorize(cell.values, cell.low, cell.high, cell.mask)
    return as_rgb(cell)


def wrap_label(text: str, width: int, scale: int = 1) -> list[str]:
    """`text` broken at spaces into lines no wider than `width` pixels at `scale` (a word
    longer than the width is cut into pieces that fit)."""
    most = max(1, (width + scale) // (6 * scale))  # a glyph is 5 wide plus 1 of spacing
    lines: list[str] = []
    for word in text.split(" "):
        pieces = [word[i : i + most] for i in range(0, len(word), most)] or [""]
        for piece in pieces:
            if lines and len(lines[-1]) + 1 + len(piece) <= most and piece is pieces[0]:
                lines[-1] += " " + piece
            else:
                lines.append(piece)
    return lines or [""]


def contact_sheet(
    rows: Sequence[Sequence[np.ndarray | ScalarMap | None]],
    column_labels: Sequence[str] = (),
    row_labels: Sequence[str] = (),
    *,
    gap: int = 4,
    background: float = 0.12,
    cell_size: tuple[int, int] | None = None,
) -> np.ndarray:
    """Tile images into a labelled grid.

    Args:
      rows: rows of cells: images ([H, W, C] in [0, 1]), `ScalarMap`s (drawn in viridis with a
        colour bar stating their range below the cell), or None (an empty cell). All cells take
        the size of the first one, or `cell_size`.
      column_labels: text above each column, broken into lines where it is wider than a cell.
      row_labels: text left of each row.
      gap: pixels between cells.
      background: grey level of the canvas.
      cell_size: (H, W) every cell is shown at (`fit_cell`; e.g. `display_size` of the first).

    Returns:
      [H', W', 3] float32 in [0, 1].
    """
    first = next(img for row in rows for img in row if img is not None)
    cell_h, cell_w = np.asarray(first[0] if isinstance(first, ScalarMap) else first).shape[:2]
    if cell_size is not None:
        cell_h, cell_w = cell_size
    scale = max(1, cell_h // 96)
    bars = bar_height(scale)
    row_h = [cell_h + (bars if any(isinstance(c, ScalarMap) for c in row) else 0) for row in rows]
    label_lines = [wrap_label(label, cell_w + gap - scale, scale) for label in column_labels]
    lines = max((len(wrapped) for wrapped in label_lines), default=0)
    label_h = ((GLYPH_HEIGHT + 2) * lines + 2) * scale if column_labels else 0
    label_w = (max((len(s) for s in row_labels), default=0) * 6 + 4) * scale if row_labels else 0
    n_cols = max(len(row) for row in rows)
    height = label_h + sum(row_h) + len(rows) * gap + gap
    width = label_w + n_cols * (cell_w + gap) + gap
    canvas = np.full((height, width, 3), background, np.float32)
    for j, wrapped in enumerate(label_lines):
        for k, line in enumerate(wrapped):
            top = (2 + k * (GLYPH_HEIGHT + 2)) * scale
            draw_text(canvas, line, top, label_w + gap + j * (cell_w + gap), scale)
    for i, row in enumerate(rows):
        top = label_h + gap + sum(row_h[:i]) + i * gap
        if i < len(row_labels):
            draw_text(canvas, row_labels[i], top + cell_h // 2 - 3 * scale, 2 * scale, scale)
        for j, image in enumerate(row):
            if image is None:
                continue
            left = label_w + gap + j * (cell_w + gap)
            tile = _cell_image(image)
            if tile.shape[:2] != (cell_h, cell_w):
                tile = fit_cell(tile, (cell_h, cell_w))
            canvas[top : top + cell_h, left : left + cell_w] = tile
            if isinstance(image, ScalarMap):
                bar = colour_bar(cell_w, scale, image.low, image.high, background)
                canvas[top + cell_h : top + cell_h + bars, left : left + cell_w] = bar
    return canvas


def labelled_grid(
    rows: Sequence[Sequence[tuple]],
    *,
    background: float = 0.12,
    cell_size: tuple[int, int] | None = None,
) -> np.ndarray:
    """A grid whose every cell has its own label: rows of (cell, label) pairs (cells as in
    `contact_sheet`, shown at `cell_size` when given), each row a `contact_sheet` with its labels
    above it, stacked.

    Returns:
      [H', W', 3] float32 in [0, 1].
    """
    sheets = [
        contact_sheet(
            [[cell for cell, _ in row]],
            [label for _, label in row],
            background=background,
            cell_size=cell_size,
        )
        for row in rows
    ]
    width = max(sheet.shape[1] for sheet in sheets)
    padded = [
        np.pad(sheet, ((0, 0), (0, width - sheet.shape[1]), (0, 0)), constant_values=background)
        for sheet in sheets
    ]
    return np.concatenate(padded, axis=0)


def _text_band(lines: Sequence[str], width: int, scale: int, background: float) -> np.ndarray:
    """[h, width, 3]: `lines` of text, each broken to fit `width`, on a band of `background`."""
    wrapped = [piece for line in lines for piece in wrap_label(line, width - 8 * scale, scale)]
    band = np.full((((GLYPH_HEIGHT + 3) * len(wrapped) + 4) * scale, width, 3), background)
    for k, line in enumerate(wrapped):
        draw_text(band, line, (3 + k * (GLYPH_HEIGHT + 3)) * scale, 4 * scale, scale)
    return band.astype(np.float32)


def titled(sheet: np.ndarray, title: str, background: float = 0.12) -> np.ndarray:
    """`sheet` [H, W, 3] with a line of text above it (broken into lines where it is wider)."""
    scale = max(1, sheet.shape[0] // 400)
    band = _text_band([title], sheet.shape[1], scale, background)
    return np.concatenate([band, sheet], axis=0)


def footnoted(sheet: np.ndarray, notes: Sequence[str], background: float = 0.12) -> np.ndarray:
    """`sheet` [H, W, 3] with `notes` (what its labels mean), one per line, below it."""
    if not notes:
        return sheet
    scale = max(1, min(sheet.shape[0] // 400, sheet.shape[1] // 600))
    return np.concatenate([sheet, _text_band(notes, sheet.shape[1], scale, background)], axis=0)
