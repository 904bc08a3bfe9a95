"""Minimal OpenEXR reader/writer (numpy + zlib) for depth maps.

The OpenCV wheel this project pins is built without OpenEXR, and 3D Ken Burns ships its depth as EXR.
This module implements the part of the OpenEXR 2 file format that single-channel or RGB float images
use: single-part *scanline* files, channels of type UINT / HALF / FLOAT, compression NONE, RLE, ZIPS
and ZIP (the zlib family: byte interleave + delta predictor).  Other compressions (PIZ, PXR24, B44,
DWA) and tiled / deep / multi-part files raise :class:`ExrError` naming the file and what is missing;
when the ``OpenEXR`` Python package (or an OpenCV build with OpenEXR) is installed, :func:`read_exr`
falls back to it for those.

Layout (OpenEXR "File Layout" document): magic ``20000630`` (int32 LE), version word (2 | flags),
header attributes ``name\\0 type\\0 size value`` ending with an empty name, an offset table (one uint64 per
chunk), then chunks ``int32 y, int32 size, data``; a chunk holds ``lines_per_chunk`` scanlines, each
scanline all channels in header (alphabetical) order, each channel ``width`` samples.
"""
from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

__all__ = ["ExrError", "read_exr", "write_exr", "read_exr_channel"]

MAGIC = 20000630
COMPRESSIONS = {0: "NONE", 1: "RLE", 2: "ZIPS", 3: "ZIP", 4: "PIZ", 5: "PXR24", 6: "B44", 7: "B44A",
                8: "DWAA", 9: "DWAB"}
LINES_PER_CHUNK = {0: 1, 1: 1, 2: 1, 3: 16, 4: 32, 5: 16, 6: 32, 7: 32, 8: 32, 9: 256}
PIXEL_TYPES = {0: np.dtype("<u4"), 1: np.dtype("<f2"), 2: np.dtype("<f4")}


class ExrError(ValueError):
    """An EXR file is malformed or uses a feature this reader does not implement."""


# ----------------------------------------------------------------------------------------------
# zlib-family (de)compression helpers
# ----------------------------------------------------------------------------------------------

def _unpredict_deinterleave(t: np.ndarray) -> bytes:
    """Inverse of OpenEXR's ZIP/RLE preprocessing: delta predictor, then split halves interleaved."""
    t = t.astype(np.uint8)
    if t.size:
        # t[i] = t[i-1] + t[i] - 128 (mod 256), with t[i-1] already decoded: a cumulative sum
        d = t.astype(np.int64)
        d[1:] -= 128
        t = (np.cumsum(d) & 0xFF).astype(np.uint8)
    n = t.size
    out = np.empty(n, np.uint8)
    half = (n + 1) // 2
    out[0::2] = t[:half]
    out[1::2] = t[half:]
    return out.tobytes()


def _interleave_predict(raw: bytes) -> bytes:
    """OpenEXR's ZIP/RLE preprocessing: even bytes then odd bytes, then a delta predictor (+128)."""
    b = np.frombuffer(raw, np.uint8)
    t = np.concatenate([b[0::2], b[1::2]]).astype(np.int64)
    if t.size:
        d = t.copy()
        d[1:] = t[1:] - t[:-1] + 128
        t = d & 0xFF
    return t.astype(np.uint8).tobytes()


def _rle_decode(data: bytes, expected: int) -> np.ndarray:
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        c = struct.unpack_from("b", data, i)[0]
        i += 1
        if c < 0:
            out += data[i:i - c]
            i += -c
        else:
            out += bytes([data[i]]) * (c + 1)
            i += 1
    if len(out) != expected:
        raise ExrError(f"RLE chunk decodes to {len(out)} bytes, expected {expected}")
    return np.frombuffer(bytes(out), np.uint8)


def _decompress(comp: int, data: bytes, expected: int, path) -> bytes:
    if comp == 0 or len(data) == expected and comp in (1, 2, 3):
        return data  # stored uncompressed (OpenEXR does this when compression would not help)
    if comp in (2, 3):
        try:
            raw = zlib.decompress(data)
        except zlib.error as e:
            raise ExrError(f"{path}: corrupt ZIP chunk ({e})") from None
        if len(raw) != expected:
            raise ExrError(f"{path}: ZIP chunk decodes to {len(raw)} bytes, expected {expected}")
        return _unpredict_deinterleave(np.frombuffer(raw, np.uint8))
    if comp == 1:
        return _unpredict_deinterleave(_rle_decode(data, expected))
    raise ExrError(f"{path}: {COMPRESSIONS.get(comp, comp)} compression is not supported by the built-in EXR "
                   f"reader (install the OpenEXR Python package, or convert the files to ZIP compression)")


# ----------------------------------------------------------------------------------------------
# header
# ----------------------------------------------------------------------------------------------

def _cstr(buf: bytes, pos: int) -> tuple[str, int]:
    end = buf.index(b"\0", pos)
    return buf[pos:end].decode("latin-1"), end + 1


def _parse_header(buf: bytes, path) -> tuple[dict, int]:
    if len(buf) < 8:
        raise ExrError(f"{path}: too short for an EXR file")
    magic, version = struct.unpack_from("<ii", buf, 0)
    if magic != MAGIC:
        raise ExrError(f"{path}: not an OpenEXR file (bad magic number)")
    if version & 0xFF != 2:
        raise ExrError(f"{path}: unsupported EXR version {version & 0xFF}")
    if version & 0x200:
        raise ExrError(f"{path}: tiled EXR files are not supported by the built-in reader")
    if version & 0x800 or version & 0x1000:
        raise ExrError(f"{path}: deep or multi-part EXR files are not supported by the built-in reader")
    pos, header = 8, {}
    while True:
        name, pos = _cstr(buf, pos)
        if not name:
            break
        typ, pos = _cstr(buf, pos)
        (size,) = struct.unpack_from("<i", buf, pos)
        pos += 4
        val = buf[pos:pos + size]
        pos += size
        if typ == "chlist":
            chans, p = [], 0
            while True:
                cname, p = _cstr(val, p)
                if not cname:
                    break
                ptype, _plinear, xs, ys = struct.unpack_from("<iB3xii", val, p)
                p += 16
                chans.append((cname, ptype, xs, ys))
            header[name] = chans
        elif typ == "box2i":
            header[name] = struct.unpack("<iiii", val)
        elif typ == "compression" or typ == "lineOrder":
            header[name] = val[0]
        else:
            header[name] = (typ, val)
    for req in ("channels", "compression", "dataWindow"):
        if req not in header:
            raise ExrError(f"{path}: header has no {req!r} attribute")
    return header, pos


# ----------------------------------------------------------------------------------------------
# public API
# ----------------------------------------------------------------------------------------------

def _read_builtin(path: Path) -> dict[str, np.ndarray]:
    buf = path.read_bytes()
    header, pos = _parse_header(buf, path)
    comp = header["compression"]
    if comp not in COMPRESSIONS:
        raise ExrError(f"{path}: unknown compression code {comp}")
    x0, y0, x1, y1 = header["dataWindow"]
    W, H = x1 - x0 + 1, y1 - y0 + 1
    chans = header["channels"]
    for name, ptype, xs, ys in chans:
        if ptype not in PIXEL_TYPES:
            raise ExrError(f"{path}: channel {name!r} has unknown pixel type {ptype}")
        if xs != 1 or ys != 1:
            raise ExrError(f"{path}: channel {name!r} is subsampled ({xs}x{ys}); not supported")
    lpc = LINES_PER_CHUNK[comp]
    n_chunks = -(-H // lpc)
    offsets = struct.unpack_from(f"<{n_chunks}Q", buf, pos)
    out = {name: np.empty((H, W), PIXEL_TYPES[pt]) for name, pt, _, _ in chans}
    row_bytes = sum(PIXEL_TYPES[pt].itemsize for _, pt, _, _ in chans) * W
    for off in offsets:
        if off + 8 > len(buf):
            raise ExrError(f"{path}: chunk offset {off} beyond the end of the file (truncated?)")
        y, size = struct.unpack_from("<ii", buf, off)
        data = buf[off + 8:off + 8 + size]
        if len(data) != size:
            raise ExrError(f"{path}: truncated chunk at scanline {y}")
        r0 = y - y0
        nrows = min(lpc, H - r0)
        if r0 < 0 or nrows <= 0:
            raise ExrError(f"{path}: chunk scanline {y} outside the data window")
        raw = _decompress(comp, data, nrows * row_bytes, path)
        p = 0
        for r in range(nrows):
            for name, pt, _, _ in chans:
                dt = PIXEL_TYPES[pt]
                out[name][r0 + r] = np.frombuffer(raw, dt, W, p)
                p += W * dt.itemsize
    return out


def _read_fallback(path: Path) -> dict[str, np.ndarray] | None:
    try:
        import OpenEXR  # type: ignore
        import Imath  # type: ignore
    except ImportError:
        return None
    f = OpenEXR.InputFile(str(path))
    hdr = f.header()
    dw = hdr["dataWindow"]
    W, H = dw.max.x - dw.min.x + 1, dw.max.y - dw.min.y + 1
    out = {}
    for name in hdr["channels"]:
        data = f.channel(name, Imath.PixelType(Imath.PixelType.FLOAT))
        out[name] = np.frombuffer(data, np.float32).reshape(H, W)
    return out


def read_exr(path: Path | str) -> dict[str, np.ndarray]:
    """All channels of a scanline EXR file as ``{name: (H, W) array}`` (float16/float32/uint32)."""
    path = Path(path)
    if not path.is_file():
        raise ExrError(f"{path}: file not found")
    try:
        return _read_builtin(path)
    except ExrError as e:
        if "not supported" not in str(e):
            raise
        alt = _read_fallback(path)
        if alt is None:
            raise
        return alt


DEPTH_CHANNEL_NAMES = ("Z", "Y", "R", "depth", "Depth", "distance", "V")


def read_exr_channel(path: Path | str, channel: str | None = None) -> np.ndarray:
    """One channel as float32 (H, W): ``channel`` if given, else the first of Z / Y / R / depth / the
    only channel."""
    chans = read_exr(path)
    if channel is not None:
        if channel not in chans:
            raise ExrError(f"{path}: no channel {channel!r} (channels: {sorted(chans)})")
        return chans[channel].astype(np.float32)
    for name in DEPTH_CHANNEL_NAMES:
        if name in chans:
            return chans[name].astype(np.float32)
    if len(chans) == 1:
        return next(iter(chans.values())).astype(np.float32)
    raise ExrError(f"{path}: cannot tell which channel is depth (channels: {sorted(chans)})")


def _attr(name: str, typ: str, value: bytes) -> bytes:
    return name.encode() + b"\0" + typ.encode() + b"\0" + struct.pack("<i", len(value)) + value


def write_exr(path: Path | str, channels: dict[str, np.ndarray] | np.ndarray, compression: str = "ZIP",
              pixel_type: str = "FLOAT") -> Path:
    """Write a scanline EXR (NONE / RLE / ZIPS / ZIP), e.g. to make test fixtures in the published format.

    ``channels``: ``{name: (H, W)}`` or a single (H, W) array (written as channel ``Y``).
    ``pixel_type``: "FLOAT" (32-bit) or "HALF".
    """
    path = Path(path)
    if isinstance(channels, np.ndarray):
        channels = {"Y": channels}
    codes = {v: k for k, v in COMPRESSIONS.items()}
    comp = codes.get(compression.upper())
    if comp not in (0, 1, 2, 3):
        raise ValueError(f"compression must be NONE, RLE, ZIPS or ZIP, got {compression!r}")
    ptype = {"FLOAT": 2, "HALF": 1}.get(pixel_type.upper())
    if ptype is None:
        raise ValueError(f"pixel_type must be FLOAT or HALF, got {pixel_type!r}")
    names = sorted(channels)
    arrays = [np.asarray(channels[n]) for n in names]
    H, W = arrays[0].shape
    if any(a.shape != (H, W) for a in arrays):
        raise ValueError("all channels must have the same (H, W) shape")
    dt = PIXEL_TYPES[ptype]
    arrays = [a.astype(dt) for a in arrays]
    chlist = b"".join(n.encode() + b"\0" + struct.pack("<iB3xii", ptype, 0, 1, 1) for n in names) + b"\0"
    header = struct.pack("<ii", MAGIC, 2)
    header += _attr("channels", "chlist", chlist)
    header += _attr("compression", "compression", bytes([comp]))
    header += _attr("dataWindow", "box2i", struct.pack("<iiii", 0, 0, W - 1, H - 1))
    header += _attr("displayWindow", "box2i", struct.pack("<iiii", 0, 0, W - 1, H - 1))
    header += _attr("lineOrder", "lineOrder", bytes([0]))
    header += _attr("pixelAspectRatio", "float", struct.pack("<f", 1.0))
    header += _attr("screenWindowCenter", "v2f", struct.pack("<ff", 0.0, 0.0))
    header += _attr("screenWindowWidth", "float", struct.pack("<f", 1.0))
    header += b"\0"
    lpc = LINES_PER_CHUNK[comp]
    chunks = []
    for y in range(0, H, lpc):
        raw = b"".join(a[r].tobytes() for r in range(y, min(H, y + lpc)) for a in arrays)
        if comp == 0:
            data = raw
        elif comp in (2, 3):
            data = zlib.compress(_interleave_predict(raw))
        else:
            data = _rle_encode(_interleave_predict(raw))
        if comp != 0 and len(data) >= len(raw):
            data = raw
        chunks.append(struct.pack("<ii", y, len(data)) + data)
    table_size = 8 * len(chunks)
    offsets, off = [], len(header) + table_size
    for c in chunks:
        offsets.append(off)
        off += len(c)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(header + struct.pack(f"<{len(offsets)}Q", *offsets) + b"".join(chunks))
    return path


def _rle_encode(data: bytes) -> bytes:
    out = bytearray()
    n, i = len(data), 0
    while i < n:
        j = i + 1
        while j < n and j - i < 128 and data[j] == data[i]:
            j += 1
        if j - i >= 3:
            out += struct.pack("b", j - i - 1) + data[i:i + 1]
            i = j
            continue
        j = i
        while j < n and j - i < 127 and not (j + 2 < n and data[j] == data[j + 1] == data[j + 2]):
            j += 1
        j = max(j, i + 1)
        out += struct.pack("b", -(j - i)) + data[i:j]
        i = j
    return bytes(out)
