"""Reading a report.html the way a test must: parsed by html.parser (every element closed in order),
its tables as rows of cell text, its images decoded as PNG by an independent reader (chunks, CRCs,
zlib stream, scanline size) and compared with the figure files they embed."""
from __future__ import annotations

import base64
import math
import re
import struct
import zlib
from html.parser import HTMLParser
from pathlib import Path

VOID = {"meta", "img", "br", "hr", "link", "input"}


class Page(HTMLParser):
    def __init__(self, text: str):
        super().__init__(convert_charrefs=True)
        self.stack: list[str] = []
        self.problems: list[str] = []
        self.tables: dict[str, list[list[str]]] = {}
        self.images: list[dict] = []
        self.ids: list[str] = []
        self.text_parts: list[str] = []
        self.tags: list[str] = []
        self._table: str | None = None
        self._row: list[str] | None = None
        self._cell: list[str] | None = None
        self.feed(text)
        self.close()
        if self.stack:
            self.problems.append(f"unclosed at the end: {self.stack}")

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self.tags.append(tag)
        if "id" in a:
            self.ids.append(a["id"])
        if tag == "img":
            self.images.append(a)
        if tag not in VOID:
            self.stack.append(tag)
        if tag == "table":
            self._table = a.get("id") or f"table{len(self.tables)}"
            self.tables[self._table] = []
        elif tag == "tr":
            self._row = []
        elif tag in ("td", "th"):
            self._cell = []

    def handle_endtag(self, tag):
        if tag in VOID:
            return
        if not self.stack or self.stack[-1] != tag:
            self.problems.append(f"</{tag}> closes {self.stack[-1] if self.stack else 'nothing'}")
            return
        self.stack.pop()
        if tag in ("td", "th") and self._cell is not None:
            self._row.append(" ".join("".join(self._cell).split()))
            self._cell = None
        elif tag == "tr" and self._row is not None:
            self.tables[self._table].append(self._row)
            self._row = None
        elif tag == "table":
            self._table = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell.append(data)
        if not self.stack or self.stack[-1] not in ("style", "script"):
            self.text_parts.append(data)

    @property
    def text(self) -> str:
        return " ".join(" ".join(self.text_parts).split())

    def table(self, table_id: str) -> list[dict[str, str]]:
        """A table's body rows as {header: cell text}."""
        head, *rows = self.tables[table_id]
        return [dict(zip(head, r)) for r in rows]


def decode_png(blob: bytes) -> tuple[int, int]:
    """Width and height of a PNG, after checking every chunk's CRC and that the zlib stream of the
    IDAT chunks inflates to exactly height scanlines of the declared width and colour type."""
    assert blob[:8] == b"\x89PNG\r\n\x1a\n", "no PNG signature"
    pos, idat, header, seen_end = 8, b"", None, False
    while pos < len(blob):
        (length,) = struct.unpack(">I", blob[pos:pos + 4])
        kind, data = blob[pos + 4:pos + 8], blob[pos + 8:pos + 8 + length]
        (crc,) = struct.unpack(">I", blob[pos + 8 + length:pos + 12 + length])
        assert zlib.crc32(kind + data) & 0xFFFFFFFF == crc, f"bad CRC in chunk {kind!r}"
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", data)
        elif kind == b"IDAT":
            idat += data
        elif kind == b"IEND":
            seen_end = True
        pos += 12 + length
    assert header is not None and seen_end, "no IHDR or no IEND"
    width, height, depth, colour = header[:4]
    channels = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}[colour]
    row = 1 + (width * channels * depth + 7) // 8
    assert len(zlib.decompress(idat)) == height * row, "image data of the wrong size"
    return width, height


def embedded_pngs(page: Page) -> list[bytes]:
    """The bytes of every <img>; each must be a data URI of a PNG."""
    out = []
    for img in page.images:
        m = re.fullmatch(r"data:image/png;base64,([A-Za-z0-9+/=]+)", img.get("src", ""))
        assert m, f"an image that is not an embedded PNG: {img.get('src', '')[:60]!r}"
        out.append(base64.b64decode(m.group(1), validate=True))
    return out


def read_page(path: Path) -> Page:
    page = Page(Path(path).read_text(encoding="utf-8"))
    assert not page.problems, page.problems
    assert len(page.ids) == len(set(page.ids)), "an id used twice"
    return page


# Numbers as the page prints them, read back.

def close(cell: str, value, digits: int = 4) -> bool:
    """A cell printed with ``digits`` significant digits holds ``value`` (None: inf)."""
    if value is None:
        return cell == "inf"
    x = float(cell)
    if value == 0:
        return x == 0
    half_unit = 0.5 * 10 ** (math.floor(math.log10(abs(value))) - digits + 1)
    return abs(x - value) <= half_unit * (1 + 1e-9)


def share(cell: str, value) -> bool:
    """A share printed as a whole percentage."""
    if value is None:
        return cell == "–"
    assert cell.endswith(" %"), cell
    return abs(float(cell[:-2]) / 100 - value) <= 0.005 + 1e-12


def delay(cell: str, value) -> bool:
    if value is None:
        return cell == "never"
    assert cell.endswith(" s"), cell
    return abs(float(cell[:-2]) - value) <= 0.005 + 1e-12
