"""Sky radiance for directions that escape the scene, importance sampling of equirect skies, and the
sky image formats: Radiance `.hdr` (RGBE), read here, and OpenEXR `.exr`, read through the `OpenEXR`
package (the `exr` extra).

Gradient sky: with y = sin(elevation) of the unit direction,

    y ≥ 0:  L = horizon + (zenith − horizon) · y
    y < 0:  L = horizon + (ground − horizon) · (−y)

continuous at the horizon and linear in y, so its integrals are closed-form: the irradiance on an
upward normal is 2π·(horizon/6 + zenith/3), and ∫L dω over the sphere is π·(2·horizon + zenith + ground).

Equirect (lat-long) sky, image (H, W, 3), continuous texel coordinates (col, row) with texel centres at
k + 0.5 (the `three.js` convention, +Y up):

    col = W · (0.5 + atan2(z, x) / 2π)      the centre column looks along +X, longitude grows towards +Z
    row = H · acos(y) / π                  row 0 looks at +Y (zenith), the last row at −Y

Lookups are bilinear, wrapping in longitude and clamping in latitude.
"""

from __future__ import annotations

import io
import re
from dataclasses import dataclass

import numpy as np

from lightprobes.sh import LUMINANCE
from worker.scene import SceneError, Sky

SKY_TYPES = ("black", "uniform", "gradient", "equirect")


def sky_radiance(sky: Sky, dirs: np.ndarray) -> np.ndarray:
    """Radiance arriving from unit directions `dirs` float (n, 3); returns float64 (n, 3), W/m²/sr.

    `dirs` must be unit length (not checked: this runs per bounce in the integrator).
    """
    dirs = np.asarray(dirs, dtype=np.float64)
    n = dirs.shape[0]
    if sky.type == "black":
        return np.zeros((n, 3))
    if sky.type == "uniform":
        return np.broadcast_to(np.asarray(sky.radiance, dtype=np.float64), (n, 3)).copy()
    if sky.type == "gradient":
        return _gradient(sky, dirs[:, 1])
    if sky.type == "equirect":
        return _equirect(np.asarray(sky.image), dirs) * float(sky.scale)
    raise ValueError(f"unknown sky type {sky.type!r}")


def _gradient(sky: Sky, y: np.ndarray) -> np.ndarray:
    horizon = np.asarray(sky.horizon, dtype=np.float64)
    up = np.clip(y, 0.0, 1.0)[:, None]
    down = np.clip(-y, 0.0, 1.0)[:, None]
    # weights sum to one, and a pure zenith, horizon or ground direction gets that colour exactly
    return horizon * (1.0 - up - down) + np.asarray(sky.zenith) * up + np.asarray(sky.ground) * down


def equirect_texel_coords(dirs: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Continuous (col, row) float64 (n,) each of unit `dirs` (n, 3), texel centres at k + 0.5."""
    col = width * (0.5 + np.arctan2(dirs[:, 2], dirs[:, 0]) / (2.0 * np.pi))
    row = height * np.arccos(np.clip(dirs[:, 1], -1.0, 1.0)) / np.pi
    return col, row


def _equirect(image: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    h, w = image.shape[:2]
    col, row = equirect_texel_coords(dirs, h, w)
    x = col - 0.5
    y = row - 0.5
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = (x - x0)[:, None]
    fy = (y - y0)[:, None]
    x0 = x0.astype(np.int64) % w
    x1 = (x0 + 1) % w
    y0 = y0.astype(np.int64)
    y1 = np.clip(y0 + 1, 0, h - 1)
    y0 = np.clip(y0, 0, h - 1)
    img = image.astype(np.float64, copy=False)
    top = img[y0, x0] * (1.0 - fx) + img[y0, x1] * fx
    bottom = img[y1, x0] * (1.0 - fx) + img[y1, x1] * fx
    return top * (1.0 - fy) + bottom * fy


# --- Radiance RGBE (.hdr) -----------------------------------------------------------------------------

_RESOLUTION = re.compile(rb"^([-+])Y (\d+) ([-+])X (\d+)$")


def read_hdr(data: bytes, field: str = "image") -> np.ndarray:
    """Decode a Radiance RGBE `.hdr` file to float32 (H, W, 3), row 0 at the top of the picture.

    Handles flat and run-length-encoded scanlines and the `-Y H +X W` / `+Y H +X W` orientations;
    `EXPOSURE` is ignored (values are taken as stored). Errors are SceneError(field, ...).
    """
    if not (data.startswith(b"#?RADIANCE") or data.startswith(b"#?RGBE")):
        raise SceneError(field, "not a Radiance .hdr file (no '#?RADIANCE' signature)")
    pos = 0
    fmt = b"32-bit_rle_rgbe"
    while True:
        end = data.find(b"\n", pos)
        if end < 0:
            raise SceneError(field, "truncated .hdr header")
        line = data[pos:end].strip()
        pos = end + 1
        if not line:
            break
        if line.startswith(b"FORMAT="):
            fmt = line[len(b"FORMAT=") :]
    if fmt != b"32-bit_rle_rgbe":
        raise SceneError(field, f"unsupported .hdr FORMAT {fmt.decode(errors='replace')!r} (only RGBE)")
    end = data.find(b"\n", pos)
    m = _RESOLUTION.match(data[pos : end if end >= 0 else len(data)].strip())
    if m is None:
        raise SceneError(field, "unsupported .hdr resolution line (expected '-Y H +X W')")
    if m.group(3) != b"+":
        raise SceneError(field, "unsupported .hdr orientation (mirrored X)")
    height, width = int(m.group(2)), int(m.group(4))
    if height == 0 or width == 0:
        raise SceneError(field, "empty .hdr image")
    pos = end + 1
    rgbe = _read_scanlines(memoryview(data)[pos:], height, width, field)
    if m.group(1) == b"+":  # stored bottom-up
        rgbe = rgbe[::-1]
    return rgbe_to_float(rgbe)


def _read_scanlines(buf: memoryview, height: int, width: int, field: str) -> np.ndarray:
    raw = np.frombuffer(buf, dtype=np.uint8)
    if not (8 <= width < 32768) or len(raw) < 4 or not (raw[0] == 2 and raw[1] == 2 and raw[2] < 128):
        if len(raw) < height * width * 4:
            raise SceneError(field, "truncated .hdr pixel data")
        return raw[: height * width * 4].reshape(height, width, 4)
    out = np.empty((height, width, 4), dtype=np.uint8)
    p = 0
    n = len(raw)
    for row in range(height):
        if p + 4 > n or raw[p] != 2 or raw[p + 1] != 2 or (int(raw[p + 2]) << 8 | int(raw[p + 3])) != width:
            raise SceneError(field, f"corrupt .hdr scanline {row}")
        p += 4
        for channel in range(4):
            x = 0
            # each run is at least one byte long, so a channel needs at most `width` runs
            for _run in range(width):
                if x >= width:
                    break
                if p >= n:
                    raise SceneError(field, "truncated .hdr pixel data")
                count = int(raw[p])
                p += 1
                if count > 128:
                    count -= 128
                    if x + count > width or p >= n:
                        raise SceneError(field, f"corrupt .hdr scanline {row}")
                    out[row, x : x + count, channel] = raw[p]
                    p += 1
                else:
                    if count == 0 or x + count > width or p + count > n:
                        raise SceneError(field, f"corrupt .hdr scanline {row}")
                    out[row, x : x + count, channel] = raw[p : p + count]
                    p += count
                x += count
    return out


def rgbe_to_float(rgbe: np.ndarray) -> np.ndarray:
    """uint8 (..., 4) RGBE → float32 (..., 3); texel value (m + 0.5)·2^(e − 136), as Radiance's own reader."""
    e = rgbe[..., 3].astype(np.int32)
    scale = np.where(e > 0, np.ldexp(1.0, e - 136), 0.0)
    return ((rgbe[..., :3].astype(np.float64) + 0.5) * scale[..., None]).astype(np.float32)


def float_to_rgbe(image: np.ndarray) -> np.ndarray:
    """float (..., 3), non-negative → uint8 (..., 4) RGBE (Radiance's encoding: mantissa of the largest channel)."""
    image = np.asarray(image, dtype=np.float64)
    peak = image.max(axis=-1)
    mant, exp = np.frexp(peak)
    ok = peak > 1e-32
    scale = np.where(ok, mant * 256.0 / np.where(ok, peak, 1.0), 0.0)
    out = np.zeros(image.shape[:-1] + (4,), dtype=np.uint8)
    out[..., :3] = np.clip(image * scale[..., None], 0, 255).astype(np.uint8)
    out[..., 3] = np.where(ok, exp + 128, 0).astype(np.uint8)
    return out


def write_hdr(image: np.ndarray) -> bytes:
    """Encode float (H, W, 3), non-negative, as a Radiance `.hdr` file.

    Scanlines are run-length framed (literal runs only) where the format allows it (8 ≤ W < 32768), so
    that no reader mistakes a flat first pixel for a run-length marker; flat otherwise.
    """
    h, w = image.shape[:2]
    head = f"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y {h} +X {w}\n".encode()
    rgbe = float_to_rgbe(image)
    if not 8 <= w < 32768:
        return head + rgbe.tobytes()
    parts = [head]
    marker = bytes([2, 2, w >> 8, w & 255])
    for row in range(h):
        parts.append(marker)
        for channel in range(4):
            line = rgbe[row, :, channel].tobytes()
            for start in range(0, w, 128):
                chunk = line[start : start + 128]
                parts.append(bytes([len(chunk)]) + chunk)
    return b"".join(parts)


# --- OpenEXR (.exr), through the maintained `OpenEXR` bindings (the `exr` extra) ----------------------

_EXR_MAGIC = b"\x76\x2f\x31\x01"
EXR_MISSING = (
    "OpenEXR (.exr) skies need the optional OpenEXR decoder: pip install 'probebake[exr]'; "
    "or convert the image to a Radiance .hdr"
)


def read_exr(data: bytes, field: str = "image", max_pixels: int | None = None) -> np.ndarray:
    """Decode an OpenEXR file's first part to float32 (H, W, 3), row 0 at the top of the picture.

    The pixels are the data window's, laid out as an `.hdr` of the same picture (the lat-long
    convention of the file's `envmap` attribute is not applied: tools export equirect skies alike in
    both formats). Channels R, G, B (A ignored), or Y alone as grey; half, float or uint. `max_pixels`
    is checked on the header, before anything is decoded. Non-finite or negative texels are refused.
    Errors are SceneError(field, ...), also where the `OpenEXR` package is not installed.
    """
    try:
        import OpenEXR
    except ImportError as exc:
        raise SceneError(field, EXR_MISSING) from exc
    if not data.startswith(_EXR_MAGIC):
        raise SceneError(field, "not an OpenEXR file (no EXR magic number)")
    try:
        # the header first, so that a huge or unusable image is refused before its pixels are decoded
        header = OpenEXR.File(io.BytesIO(data), separate_channels=True, header_only=True).header()
    except Exception as exc:  # the bindings raise RuntimeError, and assorted types on corrupt attributes
        raise SceneError(field, f"not a readable OpenEXR file ({exc})") from exc
    if header.get("type") not in (OpenEXR.scanlineimage, OpenEXR.tiledimage):
        raise SceneError(
            field, f"OpenEXR {header.get('type')} images are not supported (scanline or tiled only)"
        )
    lo, hi = header["dataWindow"]
    width, height = int(hi[0]) - int(lo[0]) + 1, int(hi[1]) - int(lo[1]) + 1
    if width <= 0 or height <= 0:
        raise SceneError(field, "empty OpenEXR image")
    if max_pixels is not None and width * height > max_pixels:
        raise SceneError(field, f"image is {width}x{height}, more than {max_pixels} texels")
    channels = {c.name: c for c in header.get("channels", [])}
    names = ("R", "G", "B") if {"R", "G", "B"} <= channels.keys() else ("Y",) if "Y" in channels else None
    if names is None:
        found = ", ".join(sorted(channels)[:8]) or "none"
        raise SceneError(field, f"OpenEXR image needs R, G and B channels (or Y); it has {found}")
    if any(channels[n].xSampling != 1 or channels[n].ySampling != 1 for n in names):
        raise SceneError(field, "OpenEXR channels with subsampling are not supported")
    try:
        pixels = OpenEXR.File(io.BytesIO(data), separate_channels=True).channels()
        planes = [np.asarray(pixels[n].pixels, dtype=np.float32) for n in names]
    except Exception as exc:  # as above: every failure here means the pixels cannot be decoded
        raise SceneError(field, f"OpenEXR pixels could not be decoded ({exc})") from exc
    image = np.stack(planes * (3 if len(planes) == 1 else 1), axis=-1)
    if image.shape != (height, width, 3):
        raise SceneError(
            field, f"OpenEXR pixels are {image.shape[:2]}, the data window says {(height, width)}"
        )
    if not np.isfinite(image).all():
        raise SceneError(field, f"OpenEXR image holds {int((~np.isfinite(image)).sum())} non-finite values")
    if (image < 0).any():
        raise SceneError(
            field,
            f"OpenEXR image holds {int((image < 0).sum())} negative values (min {float(image.min()):g})",
        )
    return np.ascontiguousarray(image)


# --- importance sampling of an equirect sky ----------------------------------------------------------

#: Every texel keeps at least this share of the mean weight, so the pdf is positive in every direction
#: (a multiple-importance estimator may then weight any direction against it).
SKY_PDF_FLOOR = 1e-3


@dataclass
class SkyDistribution:
    """Piecewise-constant distribution over an equirect image's texels, proportional to luminance (the
    3 × 3 neighbourhood's maximum, to cover the bilinear lookup) × the texel's solid angle: a row is drawn, then a column, then a point uniform in solid angle inside
    the texel (uniform in cos θ and φ), so the pdf is constant over each texel.

    density : float64 (H, W) pdf over solid angle of a direction in each texel
    weight  : float64 (H, W) probability of each texel; row_cdf : (H + 1,); col_cdf : (H, W + 1)
    """

    density: np.ndarray
    weight: np.ndarray
    row_cdf: np.ndarray
    col_cdf: np.ndarray


def sky_distribution(sky: Sky) -> SkyDistribution | None:
    """The sampling distribution of an equirect sky; None for the other types (sample them by cosine)."""
    if sky.type != "equirect":
        return None
    image = np.asarray(sky.image, dtype=np.float64)
    h, w = image.shape[:2]
    edges = np.cos(np.pi * np.arange(h + 1) / h)
    texel_solid_angle = (2.0 * np.pi / w) * (edges[:-1] - edges[1:])
    lum = np.maximum(image @ LUMINANCE, 0.0)
    # bilinear lookup spreads a texel over its neighbours' area: take the 3 × 3 maximum so that the
    # pdf is never small where the radiance is large (wrapping in longitude, clamped at the poles)
    padded = np.pad(lum, ((1, 1), (0, 0)), mode="edge")
    rows = np.maximum(np.maximum(padded[:-2], padded[1:-1]), padded[2:])
    lum = np.maximum(np.maximum(np.roll(rows, 1, axis=1), rows), np.roll(rows, -1, axis=1))
    lum = lum + SKY_PDF_FLOOR * max(float(lum.mean()), 1e-300)
    weight = lum * texel_solid_angle[:, None]
    weight /= weight.sum()
    row_sum = weight.sum(axis=1)
    row_cdf = np.concatenate([[0.0], np.cumsum(row_sum)])
    row_cdf /= row_cdf[-1]
    col_cdf = np.concatenate([np.zeros((h, 1)), np.cumsum(weight, axis=1)], axis=1) / row_sum[:, None]
    return SkyDistribution(weight / texel_solid_angle[:, None], weight, row_cdf, col_cdf)


def sample_sky(dist: SkyDistribution, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Directions float64 (n, 3) for uniforms u (n, 2) in [0, 1), and their pdf (n,) over solid angle."""
    h, w = dist.weight.shape
    row = np.clip(np.searchsorted(dist.row_cdf, u[:, 0], side="right") - 1, 0, h - 1)
    r0, r1 = dist.row_cdf[row], dist.row_cdf[row + 1]
    fy = np.clip((u[:, 0] - r0) / np.where(r1 > r0, r1 - r0, 1.0), 0.0, 1.0)
    # all rows' column cdfs in one increasing array: row r's lies in [r, r + 1]
    flat = (dist.col_cdf + np.arange(h)[:, None]).ravel()
    col = np.clip(np.searchsorted(flat, row + u[:, 1], side="right") - 1 - row * (w + 1), 0, w - 1)
    c0, c1 = dist.col_cdf[row, col], dist.col_cdf[row, col + 1]
    fx = np.clip((u[:, 1] - c0) / np.where(c1 > c0, c1 - c0, 1.0), 0.0, 1.0)
    z0, z1 = np.cos(np.pi * row / h), np.cos(np.pi * (row + 1) / h)
    y = z0 + (z1 - z0) * fy  # uniform in cos θ: uniform in solid angle within the texel's band
    phi = 2.0 * np.pi * ((col + fx) / w - 0.5)
    r = np.sqrt(np.maximum(0.0, 1.0 - y * y))
    dirs = np.stack([r * np.cos(phi), y, r * np.sin(phi)], axis=1)
    return dirs, dist.density[row, col]


def sky_pdf(dist: SkyDistribution, dirs: np.ndarray) -> np.ndarray:
    """pdf (n,) over solid angle with which `sample_sky` picks unit `dirs` (n, 3)."""
    h, w = dist.weight.shape
    col, row = equirect_texel_coords(dirs, h, w)
    r = np.clip(np.floor(row).astype(np.int64), 0, h - 1)
    c = np.clip(np.floor(col).astype(np.int64), 0, w - 1)
    return dist.density[r, c]
