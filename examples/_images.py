"""Reading frames and writing images for the examples: one reader for all of them.

read_frames: a folder of images (in natural order: f2.png before f10.png) or a video. read_image: Pillow when it is
installed (any format it reads), else numpy alone: PNG (8/16-bit, grey / RGB / palette / alpha, not interlaced; the row
filters undone with whole-row and anti-diagonal numpy steps: a 1080p PNG in well under a second), binary PPM/PGM and
.npy. Every frame comes out RGB, (H, W, 3) uint8: grey repeated, alpha dropped, 16 bits to their high byte. A file that
cannot be read raises one ValueError naming it. Videos: PyAV, OpenCV or torchvision's read_video, whichever is
installed. write_png: 8-bit grey/RGB or 16-bit grey.
"""

from __future__ import annotations

import os
import re
import struct
import zlib

import numpy as np

IMAGE_SUFFIXES = (".png", ".ppm", ".pgm", ".npy", ".jpg", ".jpeg", ".bmp", ".webp", ".tif", ".tiff")


def read_png(path: str) -> np.ndarray:
    """Minimal PNG decoder (8/16-bit, grey/grey+alpha/RGB/RGBA/palette, not interlaced) -> (H, W, C) uint8, C the file's
    channels (16 bits: the high byte). A broken or truncated file raises ValueError naming it."""
    with open(path, "rb") as f:
        data = f.read()
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise ValueError(f"{path}: not a PNG file")
    try:
        return _decode_png(data, path)
    except (zlib.error, IndexError, TypeError, struct.error, ValueError) as err:
        if isinstance(err, ValueError) and str(err).startswith(path):
            raise  # already says which file and what is wrong
        raise ValueError(f"{path}: a broken or truncated PNG ({type(err).__name__}: {err})") from None


def _decode_png(data: bytes, path: str) -> np.ndarray:
    pos, idat, palette, head = 8, [], None, None
    while pos < len(data):
        n = int.from_bytes(data[pos : pos + 4], "big")
        kind, body = data[pos + 4 : pos + 8], data[pos + 8 : pos + 8 + n]
        crc = data[pos + 8 + n : pos + 12 + n]
        if len(body) != n or len(crc) != 4:
            raise ValueError(f"{path}: a truncated PNG (its {kind.decode('latin-1')!r} chunk is cut short)")
        if int.from_bytes(crc, "big") != zlib.crc32(kind + body) & 0xFFFFFFFF:
            raise ValueError(f"{path}: a corrupt PNG (the checksum of its {kind.decode('latin-1')!r} chunk is wrong)")
        pos += 12 + n
        if kind == b"IHDR":
            head = struct.unpack(">IIBBBBB", body[:13])
        elif kind == b"PLTE":
            palette = np.frombuffer(body[: len(body) // 3 * 3], np.uint8).reshape(-1, 3)
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            break
    if head is None:
        raise ValueError(f"{path}: PNG without IHDR")
    w, h, depth, ctype, interlace = head[0], head[1], head[2], head[3], head[6]
    channels = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}.get(ctype)
    if channels is None or interlace or depth not in ((8,) if ctype == 3 else (8, 16)):
        raise ValueError(f"{path}: unsupported PNG (bit depth {depth}, colour type {ctype}, interlace {interlace})")
    if ctype == 3 and (palette is None or len(palette) == 0):
        raise ValueError(f"{path}: a palette PNG without a palette (PLTE chunk)")
    bpp = channels * depth // 8  # bytes per pixel
    pixels = zlib.decompress(b"".join(idat))
    if len(pixels) != h * (1 + w * bpp):
        raise ValueError(
            f"{path}: a broken or truncated PNG ({len(pixels)} bytes of pixel data, {w}x{h} needs {h * (1 + w * bpp)})"
        )
    raw = np.frombuffer(pixels, np.uint8).reshape(h, 1 + w * bpp)
    img = _unfilter(raw[:, 1:].reshape(h, w, bpp), raw[:, 0], path)
    if depth == 16:
        img = img.reshape(h, w, channels, 2)[..., 0]  # high byte
    img = img.reshape(h, w, channels)
    if ctype == 3:
        if int(img.max(initial=0)) >= len(palette):
            raise ValueError(f"{path}: palette index {int(img.max())} in a palette of {len(palette)} colours")
        img = palette[img[..., 0]]
    return img


def _unfilter(raw: np.ndarray, filters: np.ndarray, path: str) -> np.ndarray:
    """PNG's per-row filters undone: raw (h, w, bpp) bytes, filters (h,) -> (h, w, bpp) uint8. None, Sub and Up rows
    go whole rows at a time; with any Average or Paeth row (each byte needs the one to its left), the image goes by
    anti-diagonals: a pixel needs only its left, upper and upper-left neighbours, so each diagonal is one vectorised
    step (h + w of them)."""
    if filters.size and int(filters.max()) > 4:
        raise ValueError(f"{path}: bad PNG filter type {int(filters.max())}")
    h, w, bpp = raw.shape
    if not np.isin(filters, (3, 4)).any():
        out, prev = np.empty_like(raw), np.zeros((w, bpp), np.uint8)
        for y in range(h):
            f, line = filters[y], raw[y]
            out[y] = line if f == 0 else np.cumsum(line, axis=0, dtype=np.uint8) if f == 1 else line + prev
            prev = out[y]
        return out
    cur = np.zeros((h + 1, w + 1, bpp), np.int32)  # a zero row above and a zero column to the left
    rows = filters.astype(np.int32)
    for d in range(h + w - 1):
        ys = np.arange(max(0, d - w + 1), min(h, d + 1))
        xs = d - ys
        a, b, c = cur[ys + 1, xs], cur[ys, xs + 1], cur[ys, xs]  # left, up, upper left
        pa, pb, pc = np.abs(b - c), np.abs(a - c), np.abs(a + b - 2 * c)
        paeth = np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))
        f = rows[ys][:, None]
        pred = np.where(f == 1, a, np.where(f == 2, b, np.where(f == 3, (a + b) >> 1, np.where(f == 4, paeth, 0))))
        cur[ys + 1, xs + 1] = (raw[ys, xs] + pred) & 255
    return cur[1:, 1:].astype(np.uint8)


def read_pnm(path: str) -> np.ndarray:
    """Binary PPM (P6) / PGM (P5), maxval <= 255 -> (H, W, C) uint8; ValueError naming the file if it is broken."""
    with open(path, "rb") as f:
        data = f.read()
    fields, pos = [], 0
    while len(fields) < 4 and pos < len(data):  # magic, width, height, maxval; '#' comments allowed
        while data[pos : pos + 1].isspace():
            pos += 1
        if data[pos : pos + 1] == b"#":
            end = data.find(b"\n", pos)
            pos = len(data) if end < 0 else end
            continue
        end = pos
        while end < len(data) and not data[end : end + 1].isspace():
            end += 1
        fields.append(data[pos:end])
        pos = end
    if len(fields) < 4 or fields[0] not in (b"P5", b"P6") or not all(f.isdigit() for f in fields[1:]):
        raise ValueError(f"{path}: not a binary PGM/PPM (P5/P6) header")
    magic, w, h, maxval = fields[0], int(fields[1]), int(fields[2]), int(fields[3])
    if maxval > 255:
        raise ValueError(f"{path}: only binary 8-bit PGM/PPM (P5/P6) is supported, got maxval {maxval}")
    c = 3 if magic == b"P6" else 1
    body = data[pos + 1 : pos + 1 + w * h * c]
    if len(body) != w * h * c:
        raise ValueError(f"{path}: a truncated PGM/PPM ({len(body)} bytes of pixels, {w}x{h}x{c} needs {w * h * c})")
    return np.frombuffer(body, np.uint8).reshape(h, w, c)


def _pillow():
    try:
        from PIL import Image
    except ImportError:
        return None
    return Image


def read_npy(path: str) -> np.ndarray:
    """A frame saved with numpy: (H, W) or (H, W, C) with C in 1..4; uint8 as it is, uint16 to its high byte (as 16-bit
    PNGs are read), floats in [0, 1] scaled to 0..255. Anything else raises ValueError naming the file."""
    try:
        img = np.load(path, allow_pickle=False)
    except Exception as err:  # noqa: BLE001  (numpy raises ValueError, OSError, EOFError... for a broken file)
        raise ValueError(f"{path}: cannot be read as a .npy array ({type(err).__name__}: {err})") from None
    if img.ndim not in (2, 3) or (img.ndim == 3 and not 1 <= img.shape[2] <= 4):
        raise ValueError(f"{path}: a frame must be (H, W) or (H, W, C) with 1 to 4 channels, got shape {img.shape}")
    if img.dtype == np.uint8:
        return img
    if img.dtype == np.uint16:
        return (img >> 8).astype(np.uint8)
    if np.issubdtype(img.dtype, np.floating):
        lo, hi = (float(img.min()), float(img.max())) if img.size else (0.0, 0.0)
        if not (0.0 <= lo and hi <= 1.0):  # (also NaN)
            raise ValueError(
                f"{path}: a float frame must lie in [0, 1], got values {lo:.4g}..{hi:.4g} (a 0..255 "
                "image: save it as uint8)"
            )
        return (img.astype(np.float64) * 255.0 + 0.5).astype(np.uint8)
    raise ValueError(f"{path}: a frame must be uint8, uint16 or float in [0, 1], got {img.dtype}")


def _read_with_pillow(path: str, Image) -> np.ndarray:
    try:
        with Image.open(path) as im:
            if im.mode.startswith("I"):  # 16- or 32-bit grey: the high byte of 16 bits, as the numpy reader
                return (np.asarray(im).astype(np.int64) >> 8).clip(0, 255).astype(np.uint8)
            if im.mode == "P" and im.getpalette() is not None:  # Pillow pads a short palette with black: refused
                colours = len(im.getpalette()) // 3
                top = int(np.asarray(im).max(initial=0))
                if top >= colours:
                    raise ValueError(f"palette index {top} in a palette of {colours} colours")
            return np.array(im.convert("RGB"))
    except Exception as err:  # noqa: BLE001  (Pillow raises OSError, SyntaxError, ValueError... for a broken file)
        raise ValueError(f"{path}: cannot be read as an image ({type(err).__name__}: {err})") from None


def to_rgb(img: np.ndarray) -> np.ndarray:
    """(H, W) or (H, W, C) uint8 with C in 1..4 -> (H, W, 3): grey repeated, alpha dropped; a writable copy."""
    img = img[..., None] if img.ndim == 2 else img
    channels = img.shape[2]
    if channels in (1, 2):  # grey, grey + alpha
        img = np.repeat(img[..., :1], 3, axis=2)
    else:  # RGB, RGBA
        img = img[..., :3]
    return np.ascontiguousarray(img).copy()


def read_image(path: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB (grey repeated, alpha dropped, 16 bits to their high byte), a writable array of its own: with
    Pillow when it is installed (any format it reads), else PNG, PPM/PGM with numpy; .npy arrays as read_npy says. A
    file that cannot be read raises ValueError naming it."""
    suffix, Image = os.path.splitext(path)[1].lower(), _pillow()
    if suffix == ".npy":
        img = read_npy(path)
    elif Image is not None:
        img = _read_with_pillow(path, Image)
    elif suffix == ".png":
        img = read_png(path)
    elif suffix in (".ppm", ".pgm"):
        img = read_pnm(path)
    else:
        raise ValueError(
            f"{path}: reading {suffix} files needs Pillow (pip install pillow); PNG, PPM/PGM and .npy need nothing"
        )
    return to_rgb(img)


def natural_key(name: str) -> tuple:
    """Sort key: digit runs compared as numbers (f2 before f10), then the name itself (f01 and f1 in a fixed order)."""
    parts = re.split(r"(\d+)", name)
    return tuple(int(p) if i % 2 else p for i, p in enumerate(parts)), name


def image_names(folder: str) -> list[str]:
    """The image files of a folder in natural order (f2.png before f10.png; ValueError if it holds none)."""
    if not os.path.isdir(folder):
        raise ValueError(f"{folder!r} is not a folder")
    names = sorted((n for n in os.listdir(folder) if os.path.splitext(n)[1].lower() in IMAGE_SUFFIXES), key=natural_key)
    if not names:
        raise ValueError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {folder}")
    if _pillow() is None and (
        other := sorted({os.path.splitext(n)[1].lower() for n in names} - {".png", ".ppm", ".pgm", ".npy"})
    ):
        raise ValueError(f"{folder} holds {', '.join(other)} files: reading them needs Pillow (pip install pillow)")
    return names


def image_size(path: str) -> tuple[int, int]:
    """(height, width) of an image file, from its header where possible (nothing decoded)."""
    Image = _pillow()
    if path.lower().endswith(".npy"):
        try:
            return tuple(np.load(path, mmap_mode="r", allow_pickle=False).shape[:2])
        except Exception:  # noqa: BLE001  (read_image says what is wrong with it)
            return read_image(path).shape[:2]
    if Image is not None:
        try:
            with Image.open(path) as im:
                return im.size[1], im.size[0]
        except Exception as err:  # noqa: BLE001
            raise ValueError(f"{path}: cannot be read as an image ({type(err).__name__}: {err})") from None
    if path.lower().endswith(".png"):
        with open(path, "rb") as f:
            head = f.read(24)
        return int.from_bytes(head[20:24], "big"), int.from_bytes(head[16:20], "big")
    return read_image(path).shape[:2]


def read_frames(
    images: str | None = None, video: str | None = None, every: int = 1, on_frame=None
) -> tuple[list[np.ndarray], list[str]]:
    """The frames of a folder (in natural order) or of a video (every `every`-th), (H, W, 3) uint8 each, and their
    names. on_frame(done, total), if given, after each image of a folder is read."""
    if images is not None:
        names = image_names(images)
        frames = []
        for name in names:
            frames.append(read_image(os.path.join(images, name)))
            if on_frame is not None:
                on_frame(len(frames), len(names))
        return frames, names
    frames = read_video(video)[::every]
    if not frames:
        raise ValueError(f"no frames read from {video}")
    return frames, [f"frame{i * every:05d}" for i in range(len(frames))]


def video_reader() -> str | None:
    """The installed package that reads videos: "av" (PyAV), "cv2" (OpenCV) or "torchvision" (with read_video),
    or None."""
    import importlib.util

    for name in ("av", "cv2"):
        if importlib.util.find_spec(name) is not None:
            return name
    try:
        from torchvision.io import read_video  # noqa: F401  (newer torchvision has none)

        return "torchvision"
    except Exception:  # noqa: BLE001
        return None


VIDEO_HELP = (
    "reading a video needs PyAV (pip install av) or OpenCV (pip install opencv-python-headless); or extract its "
    "frames first: ffmpeg -i video.mp4 -vf fps=2 frames/%05d.png"
)


def read_video(path: str) -> list[np.ndarray]:
    """Every frame of a video, (H, W, 3) uint8 RGB, with PyAV, OpenCV or torchvision (the first installed)."""
    reader = video_reader()
    if reader is None:
        raise ValueError(VIDEO_HELP)
    if not os.path.isfile(path):
        raise ValueError(f"{path!r} is not a file")
    if reader == "av":
        import av

        with av.open(path) as container:
            return [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    if reader == "cv2":
        import cv2

        cap, frames = cv2.VideoCapture(path), []
        ok, frame = cap.read()
        while ok:
            frames.append(np.ascontiguousarray(frame[..., ::-1]))  # BGR -> RGB
            ok, frame = cap.read()
        cap.release()
        return frames
    from torchvision.io import read_video as tv_read

    return [f.numpy().copy() for f in tv_read(path, pts_unit="sec", output_format="THWC")[0]]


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
        f.write(
            b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", head) + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b"")
        )
