#!/usr/bin/env python3
"""Render a text capture of a terminal (e.g. `tmux capture-pane -p [-e]` of `coordinator watch`) to a PNG.

    python3 deploy/tools/render-capture.py deploy/reports/watch-capture.txt            # -> watch-capture.png
    python3 deploy/tools/render-capture.py CAPTURE.txt -o OUT.png --font-size 16

Plain UTF-8 text, or text with ANSI SGR escapes (as `capture-pane -e` writes them): the basic 16 colours
(30-37, 90-97, 40-47, 100-107), the 256-colour palette (38;5;N / 48;5;N), 24-bit colour (38;2;R;G;B), bold, dim,
italic, underline, reverse, strike-through; other escape sequences are dropped. Dark background, a monospace TTF
found on this machine (DejaVu Sans Mono, else Liberation Mono, else whatever `fc-match monospace` gives; install
one with `apt-get install -y fonts-dejavu-core`). Box-drawing lines and block elements (the dashboard's frames and
gauge bars) are drawn as exact cell-sized shapes so that they join up without gaps at any font size; every other
character comes from the font. Double-width (East Asian wide) characters take two cells. Needs Pillow
(`pip install pillow`).
"""

import argparse
import glob
import math
import os
import re
import shutil
import subprocess
import sys
import unicodedata

try:
    from PIL import Image, ImageDraw, ImageFont
except ImportError:
    sys.exit("Pillow is missing: pip install pillow")

DEFAULT_FG = (204, 204, 204)
DEFAULT_BG = (24, 24, 28)
# xterm's 16 colours
BASIC = [
    (0, 0, 0), (205, 0, 0), (0, 205, 0), (205, 205, 0), (0, 0, 238), (205, 0, 205), (0, 205, 205), (229, 229, 229),
    (127, 127, 127), (255, 0, 0), (0, 255, 0), (255, 255, 0), (92, 92, 255), (255, 0, 255), (0, 255, 255),
    (255, 255, 255),
]


def palette256(n):
    if n < 16:
        return BASIC[n]
    if n < 232:
        n -= 16
        steps = [0, 95, 135, 175, 215, 255]
        return (steps[n // 36], steps[(n // 6) % 6], steps[n % 6])
    v = 8 + 10 * (n - 232)
    return (v, v, v)


FONT_CANDIDATES = [
    ("DejaVuSansMono.ttf", "DejaVuSansMono-Bold.ttf", "DejaVuSansMono-Oblique.ttf"),
    ("LiberationMono-Regular.ttf", "LiberationMono-Bold.ttf", "LiberationMono-Italic.ttf"),
]


def find_fonts(explicit=None):
    """Returns (regular, bold or None, italic or None) paths of a monospace TTF."""
    if explicit:
        return explicit, None, None
    files = {os.path.basename(p): p for p in glob.glob("/usr/share/fonts/**/*.ttf", recursive=True)}
    for regular, bold, italic in FONT_CANDIDATES:
        if regular in files:
            return files[regular], files.get(bold), files.get(italic)
    if shutil.which("fc-match"):
        p = subprocess.run(["fc-match", "-f", "%{file}", "monospace"], capture_output=True, text=True).stdout.strip()
        if p.endswith(".ttf") and os.path.exists(p):
            return p, None, None
    sys.exit("no monospace TTF found under /usr/share/fonts: apt-get install -y fonts-dejavu-core")


class Style:
    __slots__ = ("fg", "bg", "bold", "dim", "italic", "underline", "reverse", "hidden", "strike")

    def __init__(self):
        self.fg = self.bg = None  # None: the default colour
        self.bold = self.dim = self.italic = self.underline = self.reverse = self.hidden = self.strike = False

    def copy(self):
        s = Style()
        for k in self.__slots__:
            setattr(s, k, getattr(self, k))
        return s

    def apply_sgr(self, params):
        codes = [int(p) if p.isdigit() else 0 for p in re.split("[;:]", params)] if params else [0]
        i = 0
        while i < len(codes):
            c = codes[i]
            if c == 0:
                self.__init__()
            elif c == 1:
                self.bold = True
            elif c == 2:
                self.dim = True
            elif c == 3:
                self.italic = True
            elif c == 4:
                self.underline = True
            elif c == 7:
                self.reverse = True
            elif c == 8:
                self.hidden = True
            elif c == 9:
                self.strike = True
            elif c == 22:
                self.bold = self.dim = False
            elif c == 23:
                self.italic = False
            elif c == 24:
                self.underline = False
            elif c == 27:
                self.reverse = False
            elif c == 28:
                self.hidden = False
            elif c == 29:
                self.strike = False
            elif 30 <= c <= 37:
                self.fg = BASIC[c - 30]
            elif 90 <= c <= 97:
                self.fg = BASIC[c - 90 + 8]
            elif 40 <= c <= 47:
                self.bg = BASIC[c - 40]
            elif 100 <= c <= 107:
                self.bg = BASIC[c - 100 + 8]
            elif c == 39:
                self.fg = None
            elif c == 49:
                self.bg = None
            elif c in (38, 48):
                colour = None
                if i + 2 < len(codes) and codes[i + 1] == 5:
                    colour = palette256(codes[i + 2] % 256)
                    i += 2
                elif i + 1 < len(codes) and codes[i + 1] == 2 and i + 4 < len(codes):
                    colour = tuple(min(255, v) for v in codes[i + 2:i + 5])
                    i += 4
                if colour is not None:
                    if c == 38:
                        self.fg = colour
                    else:
                        self.bg = colour
            i += 1


ESCAPE = re.compile(
    r"\x1b\[([0-?]*)[ -/]*([@-~])"  # CSI (SGR when the final byte is m)
    r"|\x1b\][^\x07\x1b]*(?:\x07|\x1b\\)"  # OSC
    r"|\x1b[P^_][^\x1b]*\x1b\\"  # DCS, PM, APC
    r"|\x1b[@-Z\\-_]"  # other two-byte escapes
)


def parse(text, tab=8):
    """Returns rows of cells; a cell is (char, Style) or None for the right half of a wide character."""
    rows = []
    style = Style()
    for line in text.replace("\r\n", "\n").split("\n"):
        row = []
        col = 0
        pos = 0
        for m in list(ESCAPE.finditer(line)) + [None]:
            chunk = line[pos:m.start()] if m else line[pos:]
            for ch in chunk:
                if ch == "\t":
                    n = tab - col % tab
                    for _ in range(n):
                        put(row, col, " ", style)
                        col += 1
                elif ch == "\r":
                    col = 0
                elif ch == "\b":
                    col = max(0, col - 1)
                elif unicodedata.category(ch) in ("Cc", "Cf") or unicodedata.combining(ch):
                    continue
                else:
                    wide = unicodedata.east_asian_width(ch) in ("W", "F")
                    put(row, col, ch, style)
                    col += 1
                    if wide:
                        put(row, col, None, style)
                        col += 1
            if m is None:
                break
            if m.group(2) == "m":
                style.apply_sgr(m.group(1))
            pos = m.end()
        rows.append(row)
    while rows and not any(c for c in rows[-1]):
        rows.pop()
    return rows


def put(row, col, ch, style):
    while len(row) <= col:
        row.append((" ", Style()))
    row[col] = None if ch is None else (ch, style.copy())


# Box drawing: per character, the weight of its arm (left, right, up, down): 0 none, 1 light, 2 heavy, 3 double.
def _box_table():
    t = {}
    light = {"─": "lr", "│": "ud", "┌": "rd", "┐": "ld", "└": "ru", "┘": "lu", "├": "udr", "┤": "udl",
             "┬": "lrd", "┴": "lru", "┼": "lrud", "╭": "rd", "╮": "ld", "╯": "lu", "╰": "ru", "╴": "l", "╵": "u",
             "╶": "r", "╷": "d"}
    heavy = {"━": "lr", "┃": "ud", "┏": "rd", "┓": "ld", "┗": "ru", "┛": "lu", "┣": "udr", "┫": "udl",
             "┳": "lrd", "┻": "lru", "╋": "lrud", "╸": "l", "╹": "u", "╺": "r", "╻": "d"}
    double = {"═": "lr", "║": "ud", "╔": "rd", "╗": "ld", "╚": "ru", "╝": "lu", "╠": "udr", "╣": "udl",
              "╦": "lrd", "╩": "lru", "╬": "lrud"}
    for table, w in ((light, 1), (heavy, 2), (double, 3)):
        for ch, arms in table.items():
            t[ch] = tuple(w if a in arms else 0 for a in "lrud")
    return t


BOX = _box_table()


def draw_box(d, ch, x0, y0, cw, chh, colour, lw):
    left, right, up, down = BOX[ch]
    cx, cy = x0 + cw // 2, y0 + chh // 2
    for arm, (ax0, ay0, ax1, ay1) in zip(
        (left, right, up, down),
        ((x0, cy, cx, cy), (cx, cy, x0 + cw - 1, cy), (cx, y0, cx, cy), (cx, cy, cx, y0 + chh - 1)),
    ):
        if not arm:
            continue
        horizontal = ay0 == ay1
        if arm == 3:  # double: two thin lines either side of the centre
            gap = max(1, lw)
            for off in (-gap, gap):
                if horizontal:
                    d.rectangle([ax0, ay0 + off, ax1, ay1 + off], fill=colour)
                else:
                    d.rectangle([ax0 + off, ay0, ax1 + off, ay1], fill=colour)
            continue
        w = lw if arm == 1 else lw * 2 + 1
        h0, h1 = -(w // 2), w - w // 2 - 1
        if horizontal:
            d.rectangle([ax0, ay0 + h0, ax1, ay1 + h1], fill=colour)
        else:
            d.rectangle([ax0 + h0, ay0, ax1 + h1, ay1], fill=colour)


def draw_block(d, ch, x0, y0, cw, chh, colour):
    """Block elements U+2580..U+2590 and the shades; returns False for a character it does not draw."""
    o = ord(ch)
    x1, y1 = x0 + cw - 1, y0 + chh - 1
    if o == 0x2580:  # upper half
        d.rectangle([x0, y0, x1, y0 + chh // 2 - 1], fill=colour)
    elif 0x2581 <= o <= 0x2588:  # lower 1/8 .. full
        h = round(chh * (o - 0x2580) / 8)
        d.rectangle([x0, y1 - h + 1, x1, y1], fill=colour)
    elif 0x2589 <= o <= 0x258F:  # left 7/8 .. 1/8
        w = max(1, round(cw * (0x2590 - o) / 8))
        d.rectangle([x0, y0, x0 + w - 1, y1], fill=colour)
    elif o == 0x2590:  # right half
        d.rectangle([x0 + cw // 2, y0, x1, y1], fill=colour)
    elif o == 0x2594:  # upper 1/8
        d.rectangle([x0, y0, x1, y0 + max(1, chh // 8) - 1], fill=colour)
    elif o == 0x2595:  # right 1/8
        d.rectangle([x1 - max(1, cw // 8) + 1, y0, x1, y1], fill=colour)
    else:
        return False
    return True


def blend(a, b, t):
    return tuple(round(x * (1 - t) + y * t) for x, y in zip(a, b))


def render(rows, fonts, size, margin):
    regular = ImageFont.truetype(fonts[0], size)
    bold = ImageFont.truetype(fonts[1], size) if fonts[1] else regular
    italic = ImageFont.truetype(fonts[2], size) if fonts[2] else regular
    ascent, descent = regular.getmetrics()
    cw = math.ceil(regular.getlength("M"))
    chh = ascent + descent
    lw = max(1, round(size / 14))
    ncols = max((len(r) for r in rows), default=1)
    img = Image.new("RGB", (2 * margin + ncols * cw, 2 * margin + max(1, len(rows)) * chh), DEFAULT_BG)
    d = ImageDraw.Draw(img)
    for r, row in enumerate(rows):
        y0 = margin + r * chh
        for c, cell in enumerate(row):
            if cell is None:
                continue
            ch, st = cell
            wide = c + 1 < len(row) and row[c + 1] is None
            x0 = margin + c * cw
            w = cw * (2 if wide else 1)
            fg, bg = st.fg or DEFAULT_FG, st.bg or DEFAULT_BG
            if st.reverse:
                fg, bg = bg, fg
            if st.dim:
                fg = blend(fg, bg, 0.45)
            if st.hidden:
                fg = bg
            if bg != DEFAULT_BG:
                d.rectangle([x0, y0, x0 + w - 1, y0 + chh - 1], fill=bg)
            if ch == " ":
                pass
            elif ch in BOX:
                draw_box(d, ch, x0, y0, cw, chh, fg, lw)
            elif not draw_block(d, ch, x0, y0, cw, chh, fg):
                font = bold if st.bold else italic if st.italic else regular
                gx = x0 + (w - font.getlength(ch)) / 2
                d.text((gx, y0), ch, font=font, fill=fg)
            if st.underline:
                d.rectangle([x0, y0 + ascent + 1, x0 + w - 1, y0 + ascent + lw], fill=fg)
            if st.strike:
                d.rectangle([x0, y0 + chh // 2, x0 + w - 1, y0 + chh // 2 + lw - 1], fill=fg)
    return img


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("capture", help="text capture (UTF-8, optionally with ANSI SGR escapes)")
    ap.add_argument("-o", "--output", help="PNG to write (default: the capture's name with .png)")
    ap.add_argument("--font", help="a monospace .ttf (default: DejaVu Sans Mono or Liberation Mono)")
    ap.add_argument("--font-size", type=int, default=15)
    ap.add_argument("--margin", type=int, default=10)
    a = ap.parse_args()
    with open(a.capture, encoding="utf-8", errors="replace") as f:
        rows = parse(f.read())
    fonts = find_fonts(a.font)
    img = render(rows, fonts, a.font_size, a.margin)
    out = a.output or os.path.splitext(a.capture)[0] + ".png"
    img.save(out, optimize=True)
    print(f"{out}: {img.width}x{img.height} px, {len(rows)} rows x {max((len(r) for r in rows), default=0)} columns, "
          f"{os.path.getsize(out)} bytes, font {os.path.basename(fonts[0])} {a.font_size}px")


if __name__ == "__main__":
    main()
