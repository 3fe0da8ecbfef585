"""Loop transfer functions of one controlled mode: a leaky integrator driving a delayed plant.

The controller of each mode is the leaky integrator of the paper's eq. (7),
``C(z) = g / (1 - f z^-1)`` (``f = 1``: the pure integrator of eq. (5)), and the plant is a delay of
``d`` frames. For an integer ``d`` (the emulator's loop, 2 frames by default) ``P(z) = z^-d``. For a
fractional ``d`` the plant is the linear interpolation between the two neighbouring whole-frame
delays::

    P(z) = z^-floor(d) ((1 - frac) + frac z^-1),   frac = d - floor(d)

which is the standard discrete model of a WFS that integrates over a frame plus a read-out/compute
delay that is not a whole number of frames: the command reaches the mirror part-way through a frame,
so each frame's correction is a weighted mix of two consecutive commands. With it, the paper's
"pure delay of 2.5 ms" at 1 kHz (``d = 2.5``) and ``g = 0.5`` gives phase margins of 33.9 deg
(``f = 1``) and 43.7 deg (``f = 0.9``): the paper's 34 deg and "44 deg for f = 0.9, 10 deg more than
the pure integrator" (Sec. 3). An exact continuous delay ``exp(-j w 2.5 ms)`` gives 32.1 and
41.3 deg instead, so the interpolated model is the one the paper used.

Frequencies are in Hz, the loop runs at ``frame_rate_hz``; ``w T = 2 pi freq / frame_rate`` is the
normalised angular frequency on the unit circle (``z = exp(j w T)``). The closed-loop poles are the
roots of ``z^(n+1) - f z^n + g ((1 - frac) z + frac)`` with ``n = floor(d)``. The stability limit of
the gain is found from the phase crossovers of ``C(z) P(z) / g``, which do not depend on ``g``: the
loop goes unstable when ``g`` reaches ``1 / |C P / g|`` at the first such crossover (Nyquist).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.linalg import solve_discrete_lyapunov
from scipy.optimize import brentq
from scipy.signal import tf2ss

from soul_ao.errors import ParameterError

__all__ = [
    "LoopModel",
    "Margins",
    "closed_loop_poles",
    "is_stable",
    "margins",
    "noise_propagation",
    "noise_tf",
    "open_loop",
    "plant",
    "rejection_bandwidth_hz",
    "rejection_tf",
    "stability_limit_gain",
]


@dataclass(frozen=True)
class LoopModel:
    """Timing of a sampled AO loop.

    Attributes:
        frame_rate_hz: loop (WFS) frame rate in Hz; the frame time is ``1 / frame_rate_hz`` s.
        delay_frames: total loop delay in frames (WFS integration + read-out + compute + mirror),
            fractional values allowed (see the module docstring for the model).
    """

    frame_rate_hz: float = 1000.0
    delay_frames: float = 2.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.frame_rate_hz) and self.frame_rate_hz > 0):
            raise ParameterError(f"frame_rate_hz must be finite and > 0, got {self.frame_rate_hz}")
        if not (math.isfinite(self.delay_frames) and self.delay_frames >= 0):
            raise ParameterError(f"delay_frames must be finite and >= 0, got {self.delay_frames}")

    @property
    def frame_time_s(self) -> float:
        """Frame time in s."""
        return 1.0 / self.frame_rate_hz

    @property
    def nyquist_hz(self) -> float:
        """Highest frequency of the sampled loop, half the frame rate, in Hz."""
        return 0.5 * self.frame_rate_hz


class Margins(NamedTuple):
    """Stability margins of an open loop ``L = C P``.

    Attributes:
        phase_margin_deg: ``180 + arg L`` at the gain crossover (``|L| = 1``); ``inf`` if ``|L|``
            never reaches 1 (then the loop cannot be destabilised by phase alone).
        gain_margin_db: ``-20 log10 |L|`` at the phase crossover (``arg L = -180 deg``); ``inf`` if
            there is none.
        crossover_hz: gain-crossover frequency in Hz (``nan`` if none).
        phase_crossover_hz: phase-crossover frequency in Hz (``nan`` if none).
    """

    phase_margin_deg: float
    gain_margin_db: float
    crossover_hz: float
    phase_crossover_hz: float


def _split_delay(delay_frames: float) -> tuple[int, float, float]:
    """Whole frames ``n`` and interpolation weights ``(a, b) = (1 - frac, frac)`` of a delay."""
    if not (math.isfinite(delay_frames) and delay_frames >= 0):
        raise ParameterError(f"delay_frames must be finite and >= 0, got {delay_frames}")
    n = int(math.floor(delay_frames))
    frac = float(delay_frames - n)
    return n, 1.0 - frac, frac


def plant(z: np.ndarray | complex, delay_frames: float) -> np.ndarray:
    """Plant ``P(z) = z^-n ((1 - frac) + frac z^-1)`` of a delay of ``delay_frames`` frames.

    For an integer delay this is ``z^-d``. ``z`` is any complex array (usually ``exp(j w T)``).
    """
    n, a, b = _split_delay(delay_frames)
    zinv = 1.0 / np.asarray(z, dtype=np.complex128)
    return zinv**n * (a + b * zinv)


def _unit_circle(freq_hz: np.ndarray | float, loop: LoopModel) -> np.ndarray:
    freq = np.asarray(freq_hz, dtype=np.float64)
    if not np.all(np.isfinite(freq)):
        raise ParameterError("freq_hz: non-finite frequency")
    return np.exp(2j * np.pi * freq / loop.frame_rate_hz)


def _check_gf(gain: np.ndarray | float, forgetting_factor: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    g = np.asarray(gain, dtype=np.float64)
    f = np.asarray(forgetting_factor, dtype=np.float64)
    if not np.all(np.isfinite(g)):
        raise ParameterError("gain: non-finite value")
    if not np.all(np.isfinite(f)):
        raise ParameterError("forgetting_factor: non-finite value")
    return g, f


def open_loop(
    freq_hz: np.ndarray | float,
    gain: np.ndarray | float,
    forgetting_factor: np.ndarray | float,
    loop: LoopModel,
) -> np.ndarray:
    """Open-loop transfer ``L = C P`` at ``freq_hz`` (broadcast with gain and forgetting factor).

    At DC with ``f = 1`` the integrator's pole makes ``L`` infinite (a complex inf).
    """
    g, f = _check_gf(gain, forgetting_factor)
    z = _unit_circle(freq_hz, loop)
    with np.errstate(divide="ignore", invalid="ignore"):
        return g * plant(z, loop.delay_frames) / (1.0 - f / z)


def _closed_loop(
    freq_hz: np.ndarray | float,
    gain: np.ndarray | float,
    forgetting_factor: np.ndarray | float,
    loop: LoopModel,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Numerator of the RTF, numerator of the NTF and their common denominator (finite at DC)."""
    g, f = _check_gf(gain, forgetting_factor)
    z = _unit_circle(freq_hz, loop)
    controller_den = 1.0 - f / z
    gp = g * plant(z, loop.delay_frames)
    return controller_den, gp, controller_den + gp


def rejection_tf(
    freq_hz: np.ndarray | float,
    gain: np.ndarray | float,
    forgetting_factor: np.ndarray | float,
    loop: LoopModel,
) -> np.ndarray:
    """Rejection transfer function ``RTF = 1 / (1 + C P)``: residual over turbulence (complex).

    For a leaky integrator ``|RTF(0)| = (1 - f) / (1 - f + g)``: it no longer rejects DC fully.
    """
    num, _, den = _closed_loop(freq_hz, gain, forgetting_factor, loop)
    return num / den


def noise_tf(
    freq_hz: np.ndarray | float,
    gain: np.ndarray | float,
    forgetting_factor: np.ndarray | float,
    loop: LoopModel,
) -> np.ndarray:
    """Noise transfer function ``NTF = C P / (1 + C P)``: mirror correction over measurement noise."""
    _, num, den = _closed_loop(freq_hz, gain, forgetting_factor, loop)
    return num / den


def _characteristic_polynomials(g: np.ndarray, f: np.ndarray, delay_frames: float) -> np.ndarray:
    """Coefficients (descending powers of z) of ``z^(n+1) - f z^n + g (a z + b)``, one row per (g, f)."""
    n, a, b = _split_delay(delay_frames)
    coeffs = np.zeros(g.shape + (n + 2,))
    coeffs[..., 0] = 1.0
    coeffs[..., 1] = -f
    coeffs[..., -2] += g * a
    coeffs[..., -1] += g * b
    return coeffs


def closed_loop_poles(
    gain: np.ndarray | float, forgetting_factor: np.ndarray | float, loop: LoopModel
) -> np.ndarray:
    """Closed-loop poles, shape ``broadcast(g, f).shape + (n + 1,)``, from batched companion matrices."""
    g, f = _check_gf(gain, forgetting_factor)
    g, f = np.broadcast_arrays(g, f)
    coeffs = _characteristic_polynomials(g.ravel(), f.ravel(), loop.delay_frames)
    order = coeffs.shape[-1] - 1
    monic = coeffs[:, 1:] / coeffs[:, :1]
    companion = np.zeros((coeffs.shape[0], order, order))
    companion[:, 0, :] = -monic
    if order > 1:
        companion[:, np.arange(1, order), np.arange(order - 1)] = 1.0
    poles = np.linalg.eigvals(companion)
    return poles.reshape(g.shape + (order,))


def is_stable(gain: np.ndarray | float, forgetting_factor: np.ndarray | float, loop: LoopModel) -> bool:
    """True iff every closed-loop pole of every (g, f) pair lies strictly inside the unit circle.

    A pure integrator with ``g = 0`` has a pole at ``z = 1`` and is reported not stable (marginal).
    """
    poles = closed_loop_poles(gain, forgetting_factor, loop)
    return bool(np.all(np.abs(poles) < 1.0))


# Cache of stability limits: (delay_frames, f) -> (g_limit, phase crossover w T in rad).
_LIMIT_CACHE: dict[tuple[float, float], tuple[float, float]] = {}
_LIMIT_CACHE_MAX = 200_000
_GRID_START = 1e-6


def _crossover_grid(delay_frames: float) -> np.ndarray:
    """Normalised frequencies ``w T`` in (0, pi) dense enough to bracket every phase crossover."""
    n_points = 1024 * (int(math.ceil(delay_frames)) + 1)
    return np.linspace(_GRID_START, np.pi * (1 - 0.5 / n_points), n_points)


def _phase_crossing_terms(theta: np.ndarray, delay_frames: float) -> tuple[np.ndarray, np.ndarray]:
    """``p = P(e^{j theta})`` and ``p e^{j theta}``: ``Im(C P / g) ~ Im(p) - f Im(p e^{j theta})``."""
    p = plant(np.exp(1j * theta), delay_frames)
    return p, p * np.exp(1j * theta)


def _compute_limits(f: np.ndarray, delay_frames: float) -> tuple[np.ndarray, np.ndarray]:
    """Stability-limit gain and its phase-crossover ``w T`` for each forgetting factor in ``f`` (1-D)."""
    theta = _crossover_grid(delay_frames)
    p, pe = _phase_crossing_terms(theta, delay_frames)
    # C P / g = p / (1 - f e^{-j theta}) = p (1 - f e^{j theta}) / |1 - f e^{-j theta}|^2, so the sign of
    # its imaginary part is that of Im(p) - f Im(p e^{j theta}), smooth at DC even for f = 1.
    s = p.imag[None, :] - f[:, None] * pe.imag[None, :]
    change = np.signbit(s[:, 1:]) != np.signbit(s[:, :-1])
    rows, cols = np.nonzero(change)
    lo, hi = theta[cols], theta[cols + 1]
    fr = f[rows]
    s_lo = s[rows, cols]
    for _ in range(52):  # vectorised bisection, to ~1e-16 rad
        mid = 0.5 * (lo + hi)
        pm, pem = _phase_crossing_terms(mid, delay_frames)
        s_mid = pm.imag - fr * pem.imag
        same = np.signbit(s_mid) == np.signbit(s_lo)
        lo = np.where(same, mid, lo)
        s_lo = np.where(same, s_mid, s_lo)
        hi = np.where(same, hi, mid)
    cross = 0.5 * (lo + hi)
    pc, _ = _phase_crossing_terms(cross, delay_frames)
    l1 = pc / (1.0 - fr * np.exp(-1j * cross))
    limit = np.full(f.shape, np.inf)
    where = np.full(f.shape, np.nan)
    candidate = l1.real < 0
    gains = np.where(candidate, 1.0 / np.abs(l1), np.inf)
    # Keep the smallest candidate gain per forgetting factor.
    order = np.lexsort((gains, rows))
    rows_s, gains_s, cross_s = rows[order], gains[order], cross[order]
    first = np.ones(rows_s.shape, dtype=bool)
    first[1:] = rows_s[1:] != rows_s[:-1]
    limit[rows_s[first]] = gains_s[first]
    where[rows_s[first]] = np.where(np.isfinite(gains_s[first]), cross_s[first], np.nan)
    # The Nyquist point z = -1, where C P / g = (-1)^n (a - b) / (1 + f) is real.
    n, a, b = _split_delay(delay_frames)
    l_nyq = (-1.0) ** n * (a - b) / (1.0 + f)
    with np.errstate(divide="ignore"):
        g_nyq = np.where(l_nyq < 0, -1.0 / l_nyq, np.inf)
    better = g_nyq < limit
    limit = np.where(better, g_nyq, limit)
    where = np.where(better, np.pi, where)
    return limit, where


def _limits(f: np.ndarray, delay_frames: float) -> tuple[np.ndarray, np.ndarray]:
    """Cached stability limits and crossover ``w T`` for an array of forgetting factors."""
    flat = f.ravel()
    unique, inverse = np.unique(flat, return_inverse=True)
    delay = float(delay_frames)
    limit_u = np.empty(unique.shape)
    where_u = np.empty(unique.shape)
    missing = []
    for i, value in enumerate(unique.tolist()):
        hit = _LIMIT_CACHE.get((delay, value))
        if hit is None:
            missing.append(i)
        else:
            limit_u[i], where_u[i] = hit
    if missing:
        idx = np.asarray(missing)
        lim, wh = _compute_limits(unique[idx], delay)
        limit_u[idx], where_u[idx] = lim, wh
        if len(_LIMIT_CACHE) + idx.size > _LIMIT_CACHE_MAX:
            _LIMIT_CACHE.clear()
        for value, gl, w in zip(unique[idx].tolist(), lim.tolist(), wh.tolist()):
            _LIMIT_CACHE[(delay, value)] = (gl, w)
    return limit_u[inverse].reshape(f.shape), where_u[inverse].reshape(f.shape)


def stability_limit_gain(forgetting_factor: np.ndarray | float, loop: LoopModel) -> np.ndarray | float:
    """Largest stable gain for each forgetting factor (the loop is stable for ``0 < g < limit``).

    Found from the phase crossovers of ``C P / g`` (vectorised over ``f``, bisection on the crossover
    frequency), cached per unique ``(delay, f)``. Classic values for the pure integrator: 2 with a
    1-frame delay, 1 with 2 frames. ``inf`` where no gain destabilises the loop (e.g. no delay).

    Raises:
        ParameterError: a forgetting factor is non-finite or outside (0, 1].
    """
    f = np.asarray(forgetting_factor, dtype=np.float64)
    if not np.all(np.isfinite(f)):
        raise ParameterError("forgetting_factor: non-finite value")
    if np.any((f <= 0) | (f > 1)):
        bad = f.ravel()[np.flatnonzero((f.ravel() <= 0) | (f.ravel() > 1))[0]]
        raise ParameterError(f"forgetting_factor must be in (0, 1], got {bad}")
    limit, _ = _limits(f, loop.delay_frames)
    return float(limit) if limit.ndim == 0 else limit


def margins(gain: float, forgetting_factor: float, loop: LoopModel) -> Margins:
    """Phase and gain margins of one mode's loop, and the frequencies where they are read.

    The gain margin is ``20 log10(g_limit / g)`` (``g_limit`` from :func:`stability_limit_gain`); the
    phase margin is the smallest ``180 + arg L`` (principal value) over the gain crossovers.
    """
    g = float(gain)
    f = float(forgetting_factor)
    if not (math.isfinite(g) and g > 0):
        raise ParameterError(f"gain must be finite and > 0 to compute margins, got {gain}")
    g_limit, theta_pc = _limits(np.asarray([f]), loop.delay_frames)
    g_limit_f, theta_pc_f = float(g_limit[0]), float(theta_pc[0])
    gain_margin_db = 20 * math.log10(g_limit_f / g) if math.isfinite(g_limit_f) else math.inf
    phase_crossover_hz = theta_pc_f * loop.frame_rate_hz / (2 * np.pi)

    def excess(theta: float) -> float:
        freq = theta * loop.frame_rate_hz / (2 * np.pi)
        return float(np.abs(open_loop(freq, g, f, loop))) - 1.0

    theta = _crossover_grid(loop.delay_frames)
    theta = np.append(theta, np.pi)
    mag = np.abs(open_loop(theta * loop.frame_rate_hz / (2 * np.pi), g, f, loop)) - 1.0
    idx = np.flatnonzero(np.signbit(mag[1:]) != np.signbit(mag[:-1]))
    best_pm, best_hz = math.inf, math.nan
    for i in idx:
        root = brentq(excess, theta[i], theta[i + 1], xtol=1e-14)
        freq = root * loop.frame_rate_hz / (2 * np.pi)
        pm = math.degrees(float(np.angle(-open_loop(freq, g, f, loop))))
        if pm < best_pm:
            best_pm, best_hz = pm, freq
    return Margins(best_pm, gain_margin_db, best_hz, phase_crossover_hz)


def rejection_bandwidth_hz(gain: float, forgetting_factor: float, loop: LoopModel) -> float:
    """Rejection bandwidth: the lowest frequency in Hz where ``|RTF|`` reaches 1 (0 dB).

    Below it the loop attenuates the turbulence, above it it amplifies it (the overshoot that Bode's
    sensitivity integral imposes). ``nan`` if ``|RTF| < 1`` up to Nyquist.
    """
    g, f = float(gain), float(forgetting_factor)
    freq = _crossover_grid(loop.delay_frames) * loop.frame_rate_hz / (2 * np.pi)
    freq = np.append(freq, loop.nyquist_hz)
    excess = np.abs(rejection_tf(freq, g, f, loop)) - 1.0
    idx = np.flatnonzero(excess >= 0)
    if idx.size == 0:
        return math.nan
    i = int(idx[0])
    if i == 0:
        return float(freq[0])
    return float(
        brentq(lambda x: float(np.abs(rejection_tf(x, g, f, loop))) - 1.0, freq[i - 1], freq[i], xtol=1e-12)
    )


def noise_propagation(
    gain: np.ndarray | float, forgetting_factor: np.ndarray | float, loop: LoopModel
) -> np.ndarray | float:
    """Noise propagation coefficient: output variance over the variance of white input noise.

    Equal to ``(1/pi) * integral_0^pi |NTF(e^{j wT})|^2 d(wT)``, i.e. the sum of the squared impulse
    response of the NTF, computed exactly from a state-space realisation and a discrete Lyapunov
    equation. For the pure integrator with a 1-frame delay it is ``g / (2 - g)``. ``inf`` for an
    unstable loop. Vectorised (by a loop) over arrays of (g, f).
    """
    g, f = _check_gf(gain, forgetting_factor)
    g_b, f_b = np.broadcast_arrays(g, f)
    out = np.empty(g_b.shape)
    n, a, b = _split_delay(loop.delay_frames)
    for index in np.ndindex(g_b.shape):
        gi, fi = float(g_b[index]), float(f_b[index])
        if gi == 0:
            out[index] = 0.0
            continue
        if not is_stable(gi, fi, loop):
            out[index] = math.inf
            continue
        den = _characteristic_polynomials(np.asarray(gi), np.asarray(fi), loop.delay_frames)
        num = np.zeros(n + 2)
        num[-2], num[-1] = gi * a, gi * b
        a_ss, b_ss, c_ss, d_ss = tf2ss(np.trim_zeros(num, "f"), den)
        gramian = solve_discrete_lyapunov(a_ss, b_ss @ b_ss.T)
        out[index] = float((c_ss @ gramian @ c_ss.T)[0, 0] + d_ss[0, 0] ** 2)
    return float(out) if out.ndim == 0 else out
