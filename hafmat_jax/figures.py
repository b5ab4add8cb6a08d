"""Contact sheets: labelled grids of images written as PNG, for people to look at.

Text is drawn with a built-in 5x7 bitmap font (upper-case letters, digits, a little punctuation),
so no font file or drawing library is needed.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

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
    " ": "00000 00000 00000 00000 00000 00000 00000",
}
_FONT = {
    ch: np.array([[c == "1" for c in row] for row in rows.split()], bool)
    for ch, rows in _GLYPHS.items()
}
GLYPH_HEIGHT, GLYPH_WIDTH = 7, 5


def text_mask(text: str, scale: int = 1) -> np.ndarray:
    """A boolean [7*scale, 6*len*scale] bitmap of `text` (lower case drawn as upper case)."""
    glyphs = [_FONT.get(ch, _FONT[" "]) for ch in text.upper()]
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


def contact_sheet(
    rows: Sequence[Sequence[np.ndarray | None]],
    column_labels: Sequence[str] = (),
    row_labels: Sequence[str] = (),
    *,
    gap: int = 4,
    background: float = 0.12,
) -> np.ndarray:
    """Tile images into a labelled grid.

    Args:
      rows: rows of images ([H, W, C] in [0, 1]; None leaves a cell empty). All cells take the
        size of the first image.
      column_labels: text above each column.
      row_labels: text left of each row.
      gap: pixels between cells.
      background: grey level of the canvas.

    Returns:
      [H', W', 3] float32 in [0, 1].
    """
    first = next(img for row in rows for img in row if img is not None)
    cell_h, cell_w = np.asarray(first).shape[:2]
    scale = max(1, cell_h // 96)
    label_h = (GLYPH_HEIGHT + 4) * scale if column_labels else 0
    label_w = (max((len(s) for s in row_labels), default=0) * 6 + 4) * scale if row_labels else 0
    n_cols = max(len(row) for row in rows)
    height = label_h + len(rows) * (cell_h + gap) + gap
    width = label_w + n_cols * (cell_w + gap) + gap
    canvas = np.full((height, width, 3), background, np.float32)
    for j, label in enumerate(column_labels):
        draw_text(canvas, label, 2 * scale, label_w + gap + j * (cell_w + gap), scale)
    for i, row in enumerate(rows):
        top = label_h + gap + i * (cell_h + gap)
        if i < len(row_labels):
            draw_text(canvas, row_labels[i], top + cell_h // 2 - 3 * scale, 2 * scale, scale)
        for j, image in enumerate(row):
            if image is None:
                continue
            left = label_w + gap + j * (cell_w + gap)
            tile = as_rgb(image)
            if tile.shape[:2] != (cell_h, cell_w):
                from skimage.transform import resize

                tile = resize(tile, (cell_h, cell_w), order=1, anti_aliasing=True)
            canvas[top : top + cell_h, left : left + cell_w] = tile
    return canvas
