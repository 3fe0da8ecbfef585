"""Multi-layer von Karman atmosphere in frozen flow, as OPD in nm on the pupil grid.

Each turbulent layer is an infinite phase screen (Assemat, Wilson & Gendron 2006, Opt. Express 14,
988): the screen is a strip a little wider than the pupil that grows along its own axis, one row
at a time, each new row drawn conditionally on a stencil of earlier rows from the exact von Karman
covariance (:func:`soul_ao.physics.von_karman.phase_covariance_rad2`). A run of any length therefore
never repeats. The stencil is multi-resolution: the last 4 rows whole, then rows ~1.5x further back
each, keeping every (k // 2)-th column of row k, then 5 points across the strip at 2, 3 and 4 screen
widths back (~34 m at SOUL scale). A screen moves along its own axis; the pupil samples it along the
layer's wind direction through rotated coordinates, with bilinear interpolation for the sub-pixel
shifts. Sampling coordinates and column weights are precomputed. A wind along a grid axis (0, 90,
180, 270 deg) puts every pupil pixel at the same sub-pixel offset from the screen nodes: the sample
is a weighted sum of strided slices of the screen, whose two row terms are kept until the pupil
crosses a screen row, so a step costs two vector operations on the pupil grid per layer. Other
directions gather the four neighbours of each pixel (a few vector operations per layer). Now and
then a layer extrudes one new row (a ~165 x 770 matrix-vector product at SOUL scale). The extrusion
model is cached and shared by all layers.

Screens are generated for r0 = 1 m (phase in rad at 500 nm) and scaled on output by
``r0_layer^(-5/6)``, with ``r0_layer = r0 * weight^(-3/5)``: the layers' Cn2 fractions add up to
the full r0, and a live seeing change is an exact rescaling of the same random fields.

The screen pitch is the pupil pixel divided by an integer, at most ``MAX_SCREEN_PITCH_M`` (2x
oversampled at 80 pupil pixels, 1x at 160), so that bilinear sampling between nodes does not wash out
the smallest scales.

Fidelity (measured, figures in test/test_atmosphere.py): the structure function of the summed,
extruded screens is 0.92 .. 1.04 of von Karman theory from 0.2 m to 2 m, 0.87 .. 0.91 at 0.1 m (one
pupil pixel, winds off the axes; 0.98 with winds along them), 0.89 .. 1.11 at 3 to 6 m. The raw
extrusion alone, without pupil sampling, is within 4 % at all separations up to 3 m. Limits: like
every Assemat screen built from a finite stencil, scales beyond the stencil (~34 m at SOUL scale,
close to L0 = 40 m) are only approximately represented; and the interpolation smoothing at one
pupil pixel changes with the sub-pixel position of the screen, a small frame-rate modulation of the
highest spatial frequencies.

Geometry: on-axis only. A layer's altitude is carried for bookkeeping but has no effect (no cone
effect, no off-axis direction). ``wind_direction_deg`` is the direction in which the turbulence
moves across the pupil, counter-clockwise from +x (pupil columns) towards +y (pupil rows).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from soul_ao.errors import ConfigError
from soul_ao.physics.pupil import Pupil
from soul_ao.physics.von_karman import phase_covariance_rad2, r0_from_seeing, rad_to_nm

# Rows of the stencil taken whole, nearest the new row.
_FULL_ROWS = 4
# Far part of the stencil: one sample row every screen width back, out to this many widths.
_TAIL_WIDTHS = 4
# Rows drawn ahead of need between compactions of the row buffer (a memmove of the kept rows).
_HEADROOM_ROWS = 512
# Rows extruded at once when a layer needs a new one (the extrusion matrix then stays in cache).
_EXTRUDE_AHEAD_ROWS = 8
# Gaussian deviates drawn per batch (rows' worth), so that a step rarely calls the generator.
_NOISE_BATCH_ROWS = 256
# Columns of margin around the pupil disc in the screen strip (bilinear neighbours + rounding).
_STRIP_MARGIN = 5
# Largest screen pitch in m. Bilinear interpolation half-way between screen nodes averages them and
# cuts the structure function at one screen pixel by up to ~30 %; a screen pitch of D/160 (2x the
# 80-pixel SOUL pupil, 1x a 160-pixel pupil) keeps the loss to a few % from 0.1 m (half a SOUL
# sub-aperture) up.
MAX_SCREEN_PITCH_M = 0.0515


@dataclass(frozen=True)
class TurbulentLayer:
    """One frozen-flow turbulent layer.

    Attributes:
        altitude_m: height above the telescope in m (bookkeeping only: on-axis geometry).
        weight: fraction of the integrated Cn2; the weights of an atmosphere sum to 1.
        wind_speed_m_s: speed in m/s at which the layer moves across the pupil.
        wind_direction_deg: direction of motion in deg, counter-clockwise from the pupil's +x axis.
    """

    altitude_m: float
    weight: float
    wind_speed_m_s: float
    wind_direction_deg: float


# The SOUL study atmosphere (facts.md): seeing 0.8" at 500 nm, L0 = 40 m. Directions are ours.
SOUL_SEEING_ARCSEC = 0.8
SOUL_OUTER_SCALE_M = 40.0
SOUL_LAYERS: tuple[TurbulentLayer, ...] = (
    TurbulentLayer(altitude_m=119.0, weight=0.70, wind_speed_m_s=2.0, wind_direction_deg=0.0),
    TurbulentLayer(altitude_m=837.0, weight=0.06, wind_speed_m_s=4.0, wind_direction_deg=90.0),
    TurbulentLayer(altitude_m=3045.0, weight=0.14, wind_speed_m_s=6.0, wind_direction_deg=180.0),
    TurbulentLayer(altitude_m=12780.0, weight=0.10, wind_speed_m_s=25.0, wind_direction_deg=270.0),
)


def _check_finite(name: str, value: float) -> float:
    """``value`` as a float, or ConfigError naming ``name`` if it is not a finite real number."""
    try:
        number = float(value)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{name} must be a real number, got {value!r}") from err
    if not math.isfinite(number):
        raise ConfigError(f"{name} must be finite, got {value!r}")
    return number


def _check_seeing(seeing_arcsec: float) -> float:
    seeing = _check_finite("seeing_arcsec", seeing_arcsec)
    if seeing <= 0:
        raise ConfigError(f"seeing_arcsec must be > 0, got {seeing_arcsec!r}")
    return seeing


def _check_wind(name: str, speed_m_s: float, direction_deg: float) -> tuple[float, float]:
    speed = _check_finite(f"{name} wind_speed_m_s", speed_m_s)
    if speed < 0:
        raise ConfigError(f"{name} wind_speed_m_s must be >= 0, got {speed_m_s!r}")
    return speed, _check_finite(f"{name} wind_direction_deg", direction_deg)


class _AssematModel:
    """Stencil and conditioning matrices of the extrusion, for r0 = 1 m (shared by all layers).

    A new row x (``width`` points) given the stencil values z is ``x = a z + b n``, n ~ N(0, 1):
    ``a = C_xz C_zz^-1`` and ``b b^T = C_xx - a C_zx`` (Assemat et al. 2006, eqs. 5-6).
    """

    def __init__(self, width: int, pixel_m: float, outer_scale_m: float, oversampling: int = 1) -> None:
        self.width = width
        self.oversampling = oversampling
        self.pitch_m = pixel_m
        self.outer_scale_m = outer_scale_m
        rows, cols = self._stencil(width)
        self.length_rows = int(rows.max())  # rows the stencil reaches back
        # Flat offsets of the stencil points from the start of the new row.
        self.offsets = (-rows * width + cols).astype(np.intp)
        z_pos = np.column_stack([-rows, cols])
        x_pos = np.column_stack([np.zeros(width, dtype=np.intp), np.arange(width)])

        def cov(p: np.ndarray, q: np.ndarray) -> np.ndarray:
            # Points lie on the integer grid: evaluate the Bessel function once per distinct distance.
            d2 = (p[:, None, 0] - q[None, :, 0]) ** 2 + (p[:, None, 1] - q[None, :, 1]) ** 2
            unique, inverse = np.unique(d2, return_inverse=True)
            values = phase_covariance_rad2(np.sqrt(unique) * pixel_m, 1.0, outer_scale_m)
            return values[inverse].reshape(d2.shape)

        c_zz, c_xz, c_xx = cov(z_pos, z_pos), cov(x_pos, z_pos), cov(x_pos, x_pos)
        # C_zz is positive definite; a tiny diagonal load keeps the Cholesky factorisation safe.
        jitter = 1e-12 * float(c_zz[0, 0])
        factor = scipy.linalg.cho_factor(c_zz + jitter * np.eye(c_zz.shape[0]), lower=True)
        self.a = scipy.linalg.cho_solve(factor, c_xz.T).T
        bbt = c_xx - self.a @ c_xz.T
        evals_b, evecs_b = np.linalg.eigh((bbt + bbt.T) / 2)
        self.b = evecs_b * np.sqrt(np.clip(evals_b, 0.0, None))

    @staticmethod
    def _stencil(width: int) -> tuple[np.ndarray, np.ndarray]:
        """Rows back (>= 1) and columns of the stencil points.

        Rows 1 to ``_FULL_ROWS`` back are taken whole; further rows, each ~1.5x further back, keep
        every (k // 2)-th column; then 5 points across the strip every screen width back. Leaving
        out any near row (e.g. row 2) biases the structure function low by ~15 % at all scales.
        """
        backs = list(range(1, _FULL_ROWS + 1))
        while backs[-1] < width:
            backs.append(int(math.ceil(backs[-1] * 1.5)))
        rows: list[np.ndarray] = []
        cols: list[np.ndarray] = []
        for back in backs:
            spacing = max(1, back // 2)
            c = np.unique(np.round(np.linspace(0, width - 1, int(math.ceil((width - 1) / spacing)) + 1)))
            rows.append(np.full(c.size, back, dtype=np.intp))
            cols.append(c.astype(np.intp))
        tail_cols = np.round(np.linspace(0, width - 1, 5)).astype(np.intp)
        for k in range(2, _TAIL_WIDTHS + 1):
            rows.append(np.full(tail_cols.size, k * width, dtype=np.intp))
            cols.append(tail_cols)
        return np.concatenate(rows), np.concatenate(cols)


@functools.lru_cache(maxsize=8)
def _assemat_model(width: int, pitch_m: float, outer_scale_m: float, oversampling: int) -> _AssematModel:
    """Shared, cached extrusion model (read-only once built): layers and atmospheres of one geometry reuse it."""
    return _AssematModel(width, pitch_m, outer_scale_m, oversampling)


def _fft_screen_rad(n_rows: int, n_cols: int, pixel_m: float, outer_scale_m: float,
                    rng: np.random.Generator) -> np.ndarray:
    """Von Karman screen for r0 = 1 m by FFT with 3 levels of subharmonics (Lane et al. 1992).

    Used only to seed the extrusion, which then replaces every row before the pupil sees it.
    """
    n = 1 << max(n_rows, n_cols).bit_length()
    size_m = n * pixel_m

    def psd(fx: np.ndarray, fy: np.ndarray) -> np.ndarray:
        return 0.023 * (fx**2 + fy**2 + outer_scale_m**-2) ** (-11 / 6)

    # In place where possible, to keep the peak memory low (~4 n x n float64 arrays): the same numbers as
    # amplitude = sqrt(psd(fx, fy)) / size, ifft2((noise[0] + 1j noise[1]) * amplitude).
    freq = np.fft.fftfreq(n, pixel_m)
    amplitude = freq[:, None] ** 2 + freq[None, :] ** 2
    amplitude += outer_scale_m**-2
    np.power(amplitude, -11 / 6, out=amplitude)
    amplitude *= 0.023
    np.sqrt(amplitude, out=amplitude)
    amplitude /= size_m
    amplitude[0, 0] = 0.0
    field = np.empty((n, n), dtype=np.complex128)
    field.real = rng.standard_normal((n, n))
    field.imag = rng.standard_normal((n, n))
    field.real *= amplitude
    field.imag *= amplitude
    del amplitude
    field = np.fft.ifft2(field)        # (not in place: numpy's ifft2 with out=its input is wrong)
    screen = field.real[:n_rows, :n_cols] * n * n
    del field
    y, x = np.mgrid[:n_rows, :n_cols] * pixel_m
    low = np.zeros_like(screen)
    for level in range(1, 4):
        df = 1.0 / (3**level * size_m)
        for i in (-1, 0, 1):
            for j in (-1, 0, 1):
                if i == 0 and j == 0:
                    continue
                c = (rng.standard_normal() + 1j * rng.standard_normal()) * np.sqrt(psd(i * df, j * df)) * df
                low += (c * np.exp(2j * np.pi * (i * df * x + j * df * y))).real
    return screen + low - low.mean()


def _axis_slice(start: int, step: int, count: int) -> slice:
    """``count`` indices ``start, start + step, ...`` as a slice (``step`` may be negative)."""
    stop = start + step * count
    return slice(start, stop if stop >= 0 else None, step)


class _LayerScreen:
    """One layer's infinite screen: a row buffer, its position and its pupil sampling.

    The screen is sampled on the whole pupil grid (the caller zeroes the pixels outside the pupil).
    Winds along the grid axes (0, 90, 180, 270 deg) map the grid onto screen nodes spaced by the
    oversampling, with one sub-pixel row offset (and one column offset, 0 or 1/2) for every pixel: the
    bilinear sample is then a weighted sum of strided slices of the row buffer. Other directions
    gather the four neighbours of each pixel through precomputed index arrays.
    """

    def __init__(self, model: _AssematModel, pupil: Pupil, grid_x_px: np.ndarray, grid_y_px: np.ndarray,
                 direction_deg: float, rng: np.random.Generator) -> None:
        """Screen for ``model``, sampled at the pupil grid's pixels ``grid_x_px``, ``grid_y_px`` (screen pixels)."""
        self.model = model
        self.rng = rng
        width = model.width
        self.keep_rows = model.length_rows + 1
        self.buffer = np.empty((self.keep_rows + _HEADROOM_ROWS, width))
        self.flat = self.buffer.reshape(-1)
        self.noise = np.empty((0, width))
        self.noise_used = 0
        self._compactions = 0          # buffer compactions so far (they move the rows)
        self.n_pixels = pupil.n_pixels
        self.x_px, self.y_px = grid_x_px.reshape(-1), grid_y_px.reshape(-1)
        # Rows the pupil window spans (any direction), plus the bilinear neighbour; even, so that
        # pixel centres fall on screen nodes at integer positions.
        self.extent_rows = model.oversampling * pupil.n_pixels + 2
        # Seed with an FFT screen, then extrude a full stencil length so every row seen is extruded.
        self.buffer[: self.keep_rows] = _fft_screen_rad(self.keep_rows, width, model.pitch_m,
                                                        model.outer_scale_m, rng)
        self.filled = self.keep_rows
        self.position = 0.0
        for _ in range(self.keep_rows):
            self._add_row()
        # Window start (float row index of the most downwind pixel), at the newest rows.
        self.position = float(self.filled - self.extent_rows - 2)
        n = pupil.n_pixels
        m = n * n
        self._r = np.empty(m)
        self._i = np.empty(m, dtype=np.intp)
        self._v = [np.empty(m) for _ in range(4)]
        self._a = np.empty(m)
        self._b = np.empty(m)
        self._grid_a = np.empty((n, n))
        self._grid_b = np.empty((n, n))
        self._scratch = np.empty((n, n))
        self._outside = ~pupil.mask
        self._cached_key: tuple | None = None
        self.set_direction(direction_deg)

    def set_direction(self, direction_deg: float) -> None:
        """Rotate the sampling coordinates: u along the motion, w across it (in pixels)."""
        self._cached_key = None
        quarter = round(direction_deg / 90.0)
        self.axis_aligned = abs(direction_deg - 90.0 * quarter) < 1e-9
        if self.axis_aligned:
            self._set_axis_aligned(quarter % 4)
            return
        theta = math.radians(direction_deg)
        u = self.x_px * math.cos(theta) + self.y_px * math.sin(theta)
        w = -self.x_px * math.sin(theta) + self.y_px * math.cos(theta)
        half = self.extent_rows / 2
        # Downwind pixels (large u) see older rows; rows grow with time. (Clipping only touches the
        # grid's corners outside the pupil.)
        self.base_rows = np.clip(half - u, 0.0, self.extent_rows - 1.0)
        cols = np.clip(w + (self.model.width - 1) / 2, 0.0, self.model.width - 1.000001)
        col0 = np.floor(cols)
        self.col_frac = cols - col0
        self.col0 = col0.astype(np.intp)

    def _set_axis_aligned(self, quarter: int) -> None:
        """Exact grid geometry for a wind along an axis: pixel (i, j) at x = o (j - h), y = o (i - h)."""
        cos, sin = ((1, 0), (0, 1), (-1, 0), (0, -1))[quarter]
        o, n = self.model.oversampling, self.n_pixels
        centre = o * (n - 1) / 2                       # o h, an integer or a half-integer
        # Screen row R = half - u + position, column C = w + (width - 1) / 2, affine in (i, j):
        self._row0 = self.extent_rows / 2 + centre * (cos + sin)
        col0 = (self.model.width - 1) / 2 + centre * (sin - cos)
        self._col_int = int(math.floor(col0))
        self._col_frac_uniform = col0 - self._col_int  # 0 or 1/2, the same for every pixel
        # Row and column steps per grid row i and per grid column j.
        self._row_steps = (-o * sin, -o * cos)
        self._col_steps = (o * cos, -o * sin)

    def _grid_view(self, row: int, col: int) -> np.ndarray:
        """The screen nodes seen by the grid pixels, (n, n), for a window starting at ``row``, ``col``."""
        n = self.n_pixels
        (ri, rj), (ci, cj) = self._row_steps, self._col_steps
        if ri == 0:         # rows follow j, columns follow i
            return self.buffer[_axis_slice(row, rj, n), _axis_slice(col, ci, n)].T
        return self.buffer[_axis_slice(row, ri, n), _axis_slice(col, cj, n)]

    def _add_row(self) -> None:
        """Extrude one row (compacting the buffer first if it is full)."""
        model, width = self.model, self.model.width
        if self.filled == self.buffer.shape[0]:
            drop = self.filled - self.keep_rows
            self.buffer[: self.keep_rows] = self.buffer[drop: self.filled]
            self.filled = self.keep_rows
            self.position -= drop
            self._compactions += 1
        if self.noise_used == self.noise.shape[0]:
            self.noise = self.rng.standard_normal((_NOISE_BATCH_ROWS, width))
            self.noise_used = 0
        start = self.filled * width
        stencil = self.flat.take(start + model.offsets)
        row = self.buffer[self.filled]
        np.dot(model.a, stencil, out=row)
        row += model.b @ self.noise[self.noise_used]
        self.noise_used += 1
        self.filled += 1

    def advance(self, shift_px: float) -> None:
        """Move the screen by ``shift_px`` pixels along its axis, extruding rows as needed.

        Rows are extruded ``_EXTRUDE_AHEAD_ROWS`` at a time, while the extrusion matrix is in cache
        (a row's values do not depend on when it is extruded: the same rows, the same noise stream).
        """
        self.position += shift_px
        if self.position + self.extent_rows + 1 > self.filled - 1:
            for _ in range(_EXTRUDE_AHEAD_ROWS):
                self._add_row()
            while self.position + self.extent_rows + 1 > self.filled - 1:
                self._add_row()

    def sample(self, out: np.ndarray) -> np.ndarray:
        """Bilinear sample of the screen (rad for r0 = 1 m) on the pupil grid, into ``out`` (n, n)."""
        if self.axis_aligned:
            return self._sample_axis_aligned(out)
        r, i, (v00, v01, v10, v11), a, b = self._r, self._i, self._v, self._a, self._b
        width = self.model.width
        np.add(self.base_rows, self.position, out=r)
        np.floor(r, out=a)
        np.subtract(r, a, out=r)  # row fraction
        i[...] = a
        i *= width
        i += self.col0
        flat = self.flat
        flat.take(i, out=v00, mode="clip")
        flat[1:].take(i, out=v01, mode="clip")
        flat[width:].take(i, out=v10, mode="clip")
        flat[width + 1:].take(i, out=v11, mode="clip")
        fc = self.col_frac
        np.subtract(v01, v00, out=a)
        a *= fc
        a += v00
        np.subtract(v11, v10, out=b)
        b *= fc
        b += v10
        flat_out = out.reshape(-1)
        np.subtract(b, a, out=flat_out)
        flat_out *= r
        flat_out += a
        return out

    def _sample_axis_aligned(self, out: np.ndarray) -> np.ndarray:
        """The axis-aligned sample ``(b - a) * row_frac + a`` (see :meth:`axis_terms`)."""
        row_frac, _ = self.axis_terms(self._grid_a, self._grid_b, 1.0, "own")
        np.multiply(self._grid_b, row_frac, out=out)
        out += self._grid_a
        return out

    def axis_terms(self, a: np.ndarray, d: np.ndarray, gain: float, slot: object) -> tuple[float, bool]:
        """Bilinear terms of an axis-aligned sample, ``sample = d * row_frac + a``, scaled by ``gain``.

        ``a`` is the column-interpolated upper row of the window, ``d`` the lower one minus ``a``,
        both on the pupil grid (any shape of n x n values), 0 outside the pupil. They change only
        when the window crosses a screen row (every few frames), so they are rebuilt only then: the
        caller keeps them between frames, in the arrays it names ``slot`` (the same slot, the same
        arrays). Returns the row fraction and whether they were rebuilt.
        (The slices are copied to contiguous arrays first: in numpy a strided copy is ~5x cheaper
        than a strided arithmetic operation.)
        """
        start = self._row0 + self.position
        row = math.floor(start)
        row_frac = start - row
        key = (row, self._compactions, gain, slot)
        if self._cached_key == key:
            return row_frac, False
        n = self.n_pixels
        a2, d2 = a.reshape(n, n), d.reshape(n, n)
        col, col_frac = self._col_int, self._col_frac_uniform
        np.copyto(a2, self._grid_view(row, col))
        np.copyto(d2, self._grid_view(row + 1, col))
        if col_frac != 0.0:          # (with col_frac 0, a = v00 + 0 (v01 - v00) = v00 exactly)
            right = self._scratch
            np.copyto(right, self._grid_view(row, col + 1))
            right -= a2
            right *= col_frac
            a2 += right
            np.copyto(right, self._grid_view(row + 1, col + 1))
            right -= d2
            right *= col_frac
            d2 += right
        d2 -= a2
        np.copyto(a2, 0.0, where=self._outside)
        np.copyto(d2, 0.0, where=self._outside)
        if gain != 1.0:
            a2 *= gain
            d2 *= gain
        self._cached_key = key
        return row_frac, True


class Atmosphere:
    """Multi-layer frozen-flow von Karman turbulence, OPD in nm on the pupil grid.

    Args:
        pupil: the pupil grid; OPD maps have shape ``(n_pixels, n_pixels)``, 0 outside the mask.
        seeing_arcsec: seeing FWHM in arcsec at 500 nm.
        outer_scale_m: von Karman outer scale L0 in m.
        layers: the turbulent layers; their weights (Cn2 fractions) sum to 1.
        frame_time_s: time one :meth:`step` advances, in s.
        seed: seed of the random fields; the same seed gives a bit-identical sequence.

    Raises:
        ConfigError: on a non-positive or non-finite seeing, outer scale or frame time, no layers,
            negative or non-finite weights, weights not summing to 1 within 1e-6, or a negative wind.
    """

    def __init__(self, pupil: Pupil, *, seeing_arcsec: float, outer_scale_m: float,
                 layers: Sequence[TurbulentLayer], frame_time_s: float, seed: int) -> None:
        if not isinstance(pupil, Pupil):
            raise ConfigError(f"pupil must be a Pupil, got {type(pupil).__name__}")
        seeing = _check_seeing(seeing_arcsec)
        self.outer_scale_m = _check_finite("outer_scale_m", outer_scale_m)
        if self.outer_scale_m <= 0:
            raise ConfigError(f"outer_scale_m must be > 0, got {outer_scale_m!r}")
        self.frame_time_s = _check_finite("frame_time_s", frame_time_s)
        if self.frame_time_s <= 0:
            raise ConfigError(f"frame_time_s must be > 0, got {frame_time_s!r}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ConfigError(f"seed must be a non-negative integer, got {seed!r}")
        layers = tuple(layers)
        if not layers:
            raise ConfigError("layers: at least one TurbulentLayer is required, got none")
        self.layers: list[TurbulentLayer] = []
        for k, layer in enumerate(layers):
            if not isinstance(layer, TurbulentLayer):
                raise ConfigError(f"layers[{k}] must be a TurbulentLayer, got {type(layer).__name__}")
            altitude = _check_finite(f"layers[{k}] altitude_m", layer.altitude_m)
            if altitude < 0:
                raise ConfigError(f"layers[{k}] altitude_m must be >= 0, got {layer.altitude_m!r}")
            weight = _check_finite(f"layers[{k}] weight", layer.weight)
            if weight < 0:
                raise ConfigError(f"layers[{k}] weight must be >= 0, got {layer.weight!r}")
            _check_wind(f"layers[{k}]", layer.wind_speed_m_s, layer.wind_direction_deg)
            self.layers.append(layer)
        total = math.fsum(layer.weight for layer in self.layers)
        if abs(total - 1.0) > 1e-6:
            raise ConfigError(f"layers: weights must sum to 1 within 1e-6, got {total!r}")

        self.pupil = pupil
        self.frame = 0
        n = pupil.n_pixels
        oversampling = max(1, math.ceil(pupil.pixel_scale_m / MAX_SCREEN_PITCH_M - 1e-9))
        pitch_m = pupil.pixel_scale_m / oversampling
        self._pitch_m = pitch_m
        x_px = pupil.x_m / pitch_m
        y_px = pupil.y_m / pitch_m
        # Odd width: the strip's centre column is a node, like the pupil centre line.
        width = oversampling * n + _STRIP_MARGIN
        model = _assemat_model(width + 1 - width % 2, pitch_m, self.outer_scale_m, oversampling)
        streams = np.random.SeedSequence(int(seed)).spawn(len(self.layers))
        self._screens = [
            _LayerScreen(model, pupil, x_px, y_px, layer.wind_direction_deg, np.random.Generator(np.random.PCG64(s)))
            for layer, s in zip(self.layers, streams)
        ]
        self._outside = ~pupil.mask
        self._map = np.zeros(pupil.mask.shape)     # OPD in nm on the grid, 0 outside the pupil
        self._tmp = np.empty(pupil.mask.shape)
        # Kept bilinear terms of the axis-aligned layers (see _compute), one row per layer.
        n_layers, n_grid = len(self.layers), pupil.mask.size
        self._a_terms = np.zeros((n_layers, n_grid))
        self._d_terms = np.zeros((n_layers, n_grid))
        self._a_sum = np.zeros(n_grid)
        self._fractions = np.zeros(n_layers)
        self._in_terms = [False] * n_layers
        self.set_seeing(seeing)

    @property
    def seeing_arcsec(self) -> float:
        """Current seeing FWHM in arcsec at 500 nm."""
        return self._seeing_arcsec

    @property
    def r0_m(self) -> float:
        """Fried parameter in m at 500 nm of the whole atmosphere."""
        return self._r0_m

    @property
    def layer_r0_m(self) -> tuple[float, ...]:
        """Fried parameter in m at 500 nm of each layer, ``r0 * weight^(-3/5)`` (inf for weight 0)."""
        return tuple(self._r0_m * layer.weight ** -0.6 if layer.weight > 0 else math.inf for layer in self.layers)

    def set_seeing(self, seeing_arcsec: float) -> None:
        """Change the seeing live: every layer's OPD is rescaled by ``(r0_new / r0_old)^(-5/6)``.

        The random fields are untouched, so the change is a pure scaling at the current frame.
        """
        self._seeing_arcsec = _check_seeing(seeing_arcsec)
        self._r0_m = r0_from_seeing(self._seeing_arcsec)
        nm_per_rad = float(rad_to_nm(1.0))
        # Phase for r0 = 1 m scales as r0^(-5/6); r0_layer^(-5/6) = r0^(-5/6) weight^(1/2).
        self._gain_nm = [nm_per_rad * self._r0_m ** (-5 / 6) * math.sqrt(layer.weight) for layer in self.layers]
        self._compute()

    def set_wind(self, layer_index: int, speed_m_s: float, direction_deg: float) -> None:
        """Change one layer's wind live.

        A speed change is continuous (the screen keeps its position); a direction change rotates
        that layer's screen about the pupil centre, a jump in the OPD at that frame only.
        """
        if isinstance(layer_index, bool) or not isinstance(layer_index, (int, np.integer)) \
                or not 0 <= layer_index < len(self.layers):
            raise ConfigError(f"layer_index must be an integer in [0, {len(self.layers)}), got {layer_index!r}")
        speed, direction = _check_wind(f"layers[{layer_index}]", speed_m_s, direction_deg)
        old = self.layers[layer_index]
        self.layers[layer_index] = TurbulentLayer(old.altitude_m, old.weight, speed, direction)
        if direction != old.wind_direction_deg:
            self._screens[layer_index].set_direction(direction)
            self._compute()

    def step(self) -> np.ndarray:
        """Advance one ``frame_time_s`` and return the OPD map in nm, shape (n_pixels, n_pixels).

        The map is a new array (0 outside the pupil mask), safe to keep.
        """
        self.advance()
        return self.opd_nm()

    def advance(self) -> None:
        """Advance one ``frame_time_s`` (read the new OPD with :meth:`opd_nm`)."""
        scale = self.frame_time_s / self._pitch_m
        for layer, screen in zip(self.layers, self._screens):
            screen.advance(layer.wind_speed_m_s * scale)
        self.frame += 1
        self._compute()

    def opd_nm(self, dtype: type = np.float64) -> np.ndarray:
        """Current OPD map in nm without advancing (a new array of ``dtype``, 0 outside the pupil mask)."""
        return self._map.astype(dtype)

    def _compute(self) -> np.ndarray:
        """Sum of the layers on the pupil grid in nm, 0 outside the pupil.

        Axis-aligned layers: ``sum_l g_l (d_l f_l + a_l)`` as one matrix-vector product of the
        kept terms ``g_l d_l`` (a layers x pixels matrix) with the row fractions ``f_l``, plus the
        kept sum of the ``g_l a_l``. Other layers are sampled and added one by one.
        """
        total = self._map
        flat = total.reshape(-1)
        changed = False
        general = []
        for k, (gain, screen) in enumerate(zip(self._gain_nm, self._screens)):
            if screen.axis_aligned and gain != 0.0:
                self._fractions[k], rebuilt = screen.axis_terms(self._a_terms[k], self._d_terms[k], gain, k)
                changed |= rebuilt or not self._in_terms[k]
                self._in_terms[k] = True
            else:
                if self._in_terms[k]:          # left the terms (direction or gain changed)
                    self._a_terms[k] = 0.0
                    self._d_terms[k] = 0.0
                    self._fractions[k] = 0.0
                    self._in_terms[k] = False
                    changed = True
                if gain != 0.0:
                    general.append((gain, screen))
        if changed:
            np.sum(self._a_terms, axis=0, out=self._a_sum)
        np.dot(self._fractions, self._d_terms, out=flat)
        flat += self._a_sum
        for gain, screen in general:
            screen.sample(self._tmp)
            self._tmp *= gain
            total += self._tmp
        if general:
            np.copyto(total, 0.0, where=self._outside)
        return total
