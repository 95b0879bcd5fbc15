"""Reading and writing images with numpy alone, for the examples (no image library needed).

read_image: PNG (8/16-bit, grey / RGB / palette / alpha, not interlaced), binary PPM/PGM, .npy, and
whatever Pillow reads (JPEG, ...) when Pillow is installed. write_png: 8-bit grey/RGB or 16-bit grey.
"""

from __future__ import annotations

import os
import struct
import zlib

import numpy as np

IMAGE_SUFFIXES = (".png", ".ppm", ".pgm", ".npy", ".jpg", ".jpeg", ".bmp", ".webp", ".tif", ".tiff")


def read_png(path: str) -> np.ndarray:
    """Minimal PNG decoder (8/16-bit, grey/grey+alpha/RGB/RGBA/palette, not interlaced) -> (H, W, C) uint8."""
    data = open(path, "rb").read()
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise ValueError(f"{path}: not a PNG file")
    pos, idat, palette, head = 8, [], None, None
    while pos < len(data):
        n = int.from_bytes(data[pos : pos + 4], "big")
        kind, body = data[pos + 4 : pos + 8], data[pos + 8 : pos + 8 + n]
        pos += 12 + n
        if kind == b"IHDR":
            head = (int.from_bytes(body[0:4], "big"), int.from_bytes(body[4:8], "big"), body[8], body[9], body[12])
        elif kind == b"PLTE":
            palette = np.frombuffer(body, np.uint8).reshape(-1, 3)
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            break
    if head is None:
        raise ValueError(f"{path}: PNG without IHDR")
    w, h, depth, ctype, interlace = head
    channels = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}.get(ctype)
    if channels is None or interlace or depth not in ((8,) if ctype == 3 else (8, 16)):
        raise ValueError(f"{path}: unsupported PNG (bit depth {depth}, colour type {ctype}, interlace {interlace})")
    bpp = channels * depth // 8  # bytes per pixel
    raw = np.frombuffer(zlib.decompress(b"".join(idat)), np.uint8).reshape(h, 1 + w * bpp)
    out = np.zeros((h, w * bpp), np.int32)
    prev = np.zeros(w * bpp, np.int32)
    for y in range(h):
        f, line = raw[y, 0], raw[y, 1:].astype(np.int32)
        if f == 1:  # Sub: running sum along each byte lane
            line = np.cumsum(line.reshape(w, bpp), axis=0).reshape(-1) % 256
        elif f == 2:  # Up
            line = (line + prev) % 256
        elif f in (3, 4):  # Average, Paeth: sequential over pixels
            line = line.copy()
            for x in range(0, w * bpp, bpp):
                left = line[x - bpp : x] if x else np.zeros(bpp, np.int32)
                up = prev[x : x + bpp]
                if f == 3:
                    pred = (left + up) // 2
                else:
                    ul = prev[x - bpp : x] if x else np.zeros(bpp, np.int32)
                    p = left + up - ul
                    pa, pb, pc = np.abs(p - left), np.abs(p - up), np.abs(p - ul)
                    pred = np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, up, ul))
                line[x : x + bpp] = (line[x : x + bpp] + pred) % 256
        elif f != 0:
            raise ValueError(f"{path}: bad PNG filter type {f}")
        out[y], prev = line, line
    img = out.astype(np.uint8).reshape(h, w, bpp)
    if depth == 16:
        img = img.reshape(h, w, channels, 2)[..., 0]  # high byte
    img = img.reshape(h, w, channels)
    if ctype == 3:
        img = palette[img[..., 0]]
    return img


def read_pnm(path: str) -> np.ndarray:
    """Binary PPM (P6) / PGM (P5), maxval <= 255 -> (H, W, C) uint8."""
    data = open(path, "rb").read()
    fields, pos = [], 0
    while len(fields) < 4:  # magic, width, height, maxval; '#' comments allowed
        while data[pos : pos + 1].isspace():
            pos += 1
        if data[pos : pos + 1] == b"#":
            pos = data.index(b"\n", pos)
            continue
        end = pos
        while not data[end : end + 1].isspace():
            end += 1
        fields.append(data[pos:end])
        pos = end
    magic, w, h, maxval = fields[0], int(fields[1]), int(fields[2]), int(fields[3])
    if magic not in (b"P5", b"P6") or maxval > 255:
        raise ValueError(f"{path}: only binary 8-bit PGM/PPM (P5/P6) is supported")
    c = 3 if magic == b"P6" else 1
    return np.frombuffer(data[pos + 1 : pos + 1 + w * h * c], np.uint8).reshape(h, w, c)


def read_image(path: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB (grey repeated, alpha dropped); float .npy arrays in [0, 1] are scaled to 0..255."""
    suffix = os.path.splitext(path)[1].lower()
    if suffix == ".png":
        img = read_png(path)
    elif suffix in (".ppm", ".pgm"):
        img = read_pnm(path)
    elif suffix == ".npy":
        img = np.load(path)
        if img.dtype != np.uint8:
            img = (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    else:
        try:
            from PIL import Image
        except ImportError as err:
            raise ValueError(f"{path}: reading {suffix} files needs Pillow (pip install pillow); PNG, PPM/PGM and .npy need nothing") from err
        with Image.open(path) as im:
            img = np.asarray(im.convert("RGB"))
    img = img[..., None] if img.ndim == 2 else img
    img = img[..., :3]
    return np.repeat(img, 3, axis=2) if img.shape[2] == 1 else img


def write_png(path: str, img: np.ndarray) -> None:
    """img: (H, W) or (H, W, 3) uint8, or (H, W) uint16."""
    img = np.ascontiguousarray(img)
    if img.dtype == np.uint16 and img.ndim == 2:
        depth, ctype, rows = 16, 0, img.astype(">u2").view(np.uint8).reshape(img.shape[0], -1)
    elif img.dtype == np.uint8 and img.ndim in (2, 3):
        depth, ctype = 8, (0 if img.ndim == 2 else 2)
        rows = img.reshape(img.shape[0], -1)
    else:
        raise ValueError(f"write_png takes (H, W[, 3]) uint8 or (H, W) uint16, got {img.shape} {img.dtype}")
    h, w = img.shape[:2]
    raw = np.concatenate([np.zeros((h, 1), np.uint8), rows], axis=1).tobytes()  # filter 0 on every row

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)

    head = struct.pack(">IIBBBBB", w, h, depth, ctype, 0, 0, 0)
    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", head) + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))
