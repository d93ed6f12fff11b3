"""Time-frequency analysis of responses: band-split Morlet wavelets (PyWavelets), masked
EMD and Hilbert-Huang spectra (the ``emd`` package). Plain NumPy, no JAX.

Frequencies are angular and non-dimensional (the units of Table 1), times are
non-dimensional, signals are uniformly sampled with step ``dt``. Arrays of IMFs are
shaped ``[samples, imfs]`` as in ``emd``. ``emd`` (GPL-2.0-or-later) is imported, never
copied.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence

import numpy as np
import pywt
from scipy.signal import find_peaks

MORLET_BANDWIDTH = 1.5  # B of PyWavelets' "cmorB-C": envelope exp(-t^2 / B)



@functools.cache
def _emd():
    """The ``emd`` package, imported without its import-time logging set-up: emd calls
    ``logging.config.dictConfig`` with ``disable_existing_loggers``, which silences
    every logger already in the process and closes every handler (absl's closes the
    stream it was made with: a test run's captured stderr), and binds a handler to the
    ``sys.stdout`` of that moment (its warnings would go into JSON printed on stdout).
    Its records go to the root logger instead, from WARNING up."""
    import logging
    import logging.config
    import sys
    from unittest import mock

    logger = logging.getLogger("emd")
    logger.setLevel(logging.WARNING)
    if "emd" not in sys.modules:
        with mock.patch.object(logging.config, "dictConfig", lambda config: None):
            import emd  # noqa: F401
    for handler in list(logger.handlers):  # imported before nesjax: its handler goes
        logger.removeHandler(handler)
    logger.propagate = True
    return sys.modules["emd"]

def _check_dt(dt) -> float:
    try:
        dt = float(dt)
    except (TypeError, ValueError):
        raise ValueError(f"dt must be a positive number, got {dt!r}") from None
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be finite and > 0, got {dt!r}")
    return dt


def _check_signal(signal, dt, name: str = "signal") -> tuple[np.ndarray, float]:
    try:
        x = np.asarray(signal, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be an array of real numbers") from None
    if x.ndim != 1 or x.size < 16:
        raise ValueError(f"{name} must be 1-D with at least 16 samples, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return x, _check_dt(dt)


def _check_imfs(imfs) -> np.ndarray:
    try:
        C = np.asarray(imfs, dtype=float)
    except (TypeError, ValueError):
        raise ValueError("imfs must be an array of real numbers [samples, imfs]") from None
    C = np.atleast_2d(C.T).T  # a single IMF as a column
    if C.ndim != 2 or C.shape[0] < 16 or C.shape[1] < 1:
        raise ValueError(f"imfs must be [samples, imfs] with at least 16 samples and one IMF, got shape {C.shape}")
    if not np.all(np.isfinite(C)):
        raise ValueError("imfs contain NaN or infinite values")
    zero = np.flatnonzero(~np.any(C, axis=0))
    if zero.size:
        raise ValueError(f"IMF {int(zero[0]) + 1} is zero everywhere: nothing to analyse")
    return C


def _check_pairs(pairs, what: str, *, allow_none: bool = True):
    """A list of (a, b) number pairs (masks, bands), or None; ValueError otherwise."""
    if pairs is None:
        if allow_none:
            return None
        raise ValueError(f"{what} must be a list of pairs")
    if isinstance(pairs, str):
        raise ValueError(f"{what} must be a list of (number, number) pairs, got {pairs!r}")
    out = []
    try:
        for item in pairs:
            a, b = item
            out.append((float(a), float(b)))
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a list of (number, number) pairs, got {pairs!r}") from None
    if not out:
        raise ValueError(f"{what} is empty: give at least one pair (or None for the default)")
    return out


# -- spectrum and bands ----------------------------------------------------------------


def amplitude_spectrum(signal, dt) -> tuple[np.ndarray, np.ndarray]:
    """One-sided FFT amplitude spectrum: (omega, |X|), scaled so a sinusoid of amplitude
    A that fills the record shows a peak of about A."""
    x, dt = _check_signal(signal, dt)
    X = np.fft.rfft(x - x.mean())
    omega = 2 * np.pi * np.fft.rfftfreq(x.size, dt)
    return omega, 2.0 * np.abs(X) / x.size


def dominant_frequencies(signal, dt, *, max_peaks: int = 8, prominence: float = 0.05) -> np.ndarray:
    """Angular frequencies of the dominant spectral peaks (ascending), those with a
    prominence of at least ``prominence`` times the largest peak."""
    omega, amp = amplitude_spectrum(signal, dt)
    peaks, props = find_peaks(amp, prominence=prominence * amp.max())
    order = np.argsort(props["prominences"])[::-1][:max_peaks]
    return np.sort(omega[peaks[order]])


def split_bands(signal, dt, *, max_peaks: int = 8, prominence: float = 0.05) -> list[tuple[float, float]]:
    """Bands around the dominant peaks, with edges at the geometric midpoints between
    neighbouring peaks (the paper's reason: one Morlet centre frequency cannot resolve
    components as far apart as 8.7 and 200)."""
    peaks = dominant_frequencies(signal, dt, max_peaks=max_peaks, prominence=prominence)
    nyq = np.pi / float(dt)
    if peaks.size == 0:
        raise ValueError("no spectral peak found: is the signal constant?")
    mids = np.sqrt(peaks[1:] * peaks[:-1])
    lo = np.concatenate([[peaks[0] / 2.0], mids])
    hi = np.concatenate([mids, [min(peaks[-1] * 2.0, 0.8 * nyq)]])
    return [(float(a), float(b)) for a, b in zip(lo, hi)]


# -- wavelet transform -----------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class WaveletTransform:
    """Stitched band-wise CWT: ``amplitude[i, k]`` at ``omega[i]``, time ``t[k]``.

    Normalisation: ``amplitude`` = 2 |W| / sqrt(scale), so that a sinusoid of amplitude
    A shows A on its ridge (PyWavelets' W is L2-normalised). A band's wavelet e-folding
    half-width at frequency omega is sqrt(B) C 2 pi / omega.

    Attributes:
        t: sample times ``(n_t,)``.
        omega: angular frequencies ``(n_omega,)``, ascending over all bands.
        amplitude: ``(n_omega, n_t)`` amplitudes.
        coi: ``(n_t,)`` lowest frequency outside the cone of influence at each time
            (below it, edge effects).
        bands: each band's ``(omega_lo, omega_hi)``.
        centre: each band's Morlet centre frequency C.
    """

    t: np.ndarray
    omega: np.ndarray
    amplitude: np.ndarray
    coi: np.ndarray
    bands: list[tuple[float, float]]
    centre: list[float]

    def ridge(self, band: int | None = None) -> np.ndarray:
        """Frequency of the largest amplitude at each time, refined by a parabola
        through the three grid points around the maximum.

        Args:
            band: index into ``bands`` (None: all frequencies).

        Returns:
            ``(n_t,)`` angular frequencies.
        """
        sel = np.arange(self.omega.size)
        if band is not None:
            lo, hi = self.bands[band]
            sel = np.flatnonzero((self.omega >= lo) & (self.omega <= hi))
        amp = self.amplitude[sel]
        logw = np.log(self.omega[sel])
        i = np.clip(np.argmax(amp, axis=0), 1, sel.size - 2)
        k = np.arange(amp.shape[1])
        y0, y1, y2 = amp[i - 1, k], amp[i, k], amp[i + 1, k]
        den = y0 - 2 * y1 + y2
        shift = np.where(den != 0, 0.5 * (y0 - y2) / np.where(den != 0, den, 1), 0.0)
        step = logw[i + 1] - logw[i]
        return np.exp(logw[i] + np.clip(shift, -1, 1) * step)


def _centre_for(lo: float, hi: float) -> float:
    # Relative frequency resolution of cmorB-C is 1 / (2 pi C sqrt(B/2)); ask for a
    # eighth of the band's relative width, within sensible limits.
    width = (hi - lo) / np.sqrt(hi * lo)
    return float(np.clip(8.0 / (2 * np.pi * np.sqrt(MORLET_BANDWIDTH / 2) * width), 2.0, 12.0))


def cwt(
    signal,
    dt,
    omegas=None,
    bands: Sequence[tuple[float, float]] | None = None,
    *,
    n_per_band: int = 120,
    mirror: bool = True,
    centre: Sequence[float] | None = None,
) -> WaveletTransform:
    """Band-split complex-Morlet wavelet transform through ``pywt.cwt(method="fft")``.

    Each band gets its own Morlet centre frequency, because one centre frequency
    cannot resolve components as far apart as the paper's 8.7 and 200. Scales follow
    from frequencies analytically, scale = C / (f dt) with f = omega / 2 pi (not from
    PyWavelets' ``central_frequency``, which is estimated on a coarse grid).

    Args:
        signal: 1-D real samples.
        dt: sampling interval (> 0).
        omegas: the angular-frequency grid (default: ``n_per_band`` geometric points
            per band).
        bands: ``[(omega_lo, omega_hi), ...]`` (default ``split_bands(signal, dt)``,
            bands around the dominant spectral peaks).
        n_per_band: grid points per band when ``omegas`` is not given.
        mirror: extend the signal by its mirror images before transforming (less edge
            effect) and trim back.
        centre: one Morlet centre frequency per band (default: from each band's width).

    Returns:
        A ``WaveletTransform``.

    Raises:
        ValueError: for a bad signal, dt, band or grid.
    """
    x, dt = _check_signal(signal, dt)
    bands = split_bands(x, dt) if bands is None else _check_pairs(bands, "bands", allow_none=False)
    nyq = np.pi / dt
    for lo, hi in bands:
        if not (0 < lo < hi <= nyq):
            raise ValueError(f"band ({lo}, {hi}) must satisfy 0 < lo < hi <= Nyquist ({nyq:.4g})")
    if centre is not None:
        centre = np.atleast_1d(np.asarray(centre, dtype=float))
        if centre.ndim != 1 or centre.size != len(bands):
            raise ValueError(f"centre must give one Morlet centre frequency per band ({len(bands)}), got {centre.size}")
        if not np.all(np.isfinite(centre) & (centre > 0)):
            raise ValueError(f"centre frequencies must be finite and > 0, got {centre.tolist()}")
    if isinstance(n_per_band, bool) or int(n_per_band) != n_per_band or n_per_band < 3:
        raise ValueError(f"n_per_band must be an integer >= 3, got {n_per_band!r}")
    centres = [(_centre_for(lo, hi) if centre is None else float(c)) for (lo, hi), c in
               zip(bands, centre if centre is not None else [None] * len(bands))]
    n = x.size
    xe = np.concatenate([x[::-1], x, x[::-1]]) if mirror else x
    off = n if mirror else 0
    rows, freqs, coi_widths = [], [], []
    for b, ((lo, hi), C) in enumerate(zip(bands, centres)):
        if omegas is None:
            w = np.geomspace(lo, hi, n_per_band)
        else:
            w = np.asarray(omegas, float)
            w = w[(w >= lo) & ((w < hi) if b < len(bands) - 1 else (w <= hi))]
            if w.size == 0:
                raise ValueError(f"omegas has no frequency inside band {b} ({lo:g}, {hi:g})")
        scales = C * 2 * np.pi / (w * dt)
        coef, _ = pywt.cwt(xe, scales, f"cmor{MORLET_BANDWIDTH}-{C}", sampling_period=dt, method="fft")
        rows.append(2.0 * np.abs(coef[:, off: off + n]) / np.sqrt(scales)[:, None])
        freqs.append(w)
        coi_widths.append(np.sqrt(MORLET_BANDWIDTH) * C * 2 * np.pi / w)
    omega = np.concatenate(freqs)
    amplitude = np.concatenate(rows)
    order = np.argsort(omega)
    omega, amplitude = omega[order], amplitude[order]
    width = np.concatenate(coi_widths)[order]
    t = dt * np.arange(n)
    edge = np.minimum(t, t[-1] - t)  # distance to the nearest end
    # lowest frequency whose wavelet half-width fits within the distance to an edge
    inside = width[:, None] <= edge[None, :]
    coi = np.where(inside.any(axis=0), omega[np.argmax(inside, axis=0)], np.inf)
    return WaveletTransform(t=t, omega=omega, amplitude=amplitude, coi=coi, bands=bands, centre=centres)


# -- masked EMD ------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class EMDResult:
    """Result of ``masked_emd``.

    Attributes:
        imfs: intrinsic mode functions, ``[samples, imfs]``.
        residual: x - sum of the IMFs (what no IMF holds: trend and leftovers).
        mask_omegas, mask_amps: the masking signals used (angular frequency,
            amplitude; amplitude NaN in automatic mode).
        residual_energy: sum(residual^2) / sum(x^2), the share of the signal's
            energy that no IMF captured (small for a complete decomposition).
        orthogonality_index: IO of Huang et al. (1998), scalar.
        orthogonality_matrix: pairwise IO_jk (IMFs and residual).
    """

    imfs: np.ndarray
    residual: np.ndarray
    mask_omegas: np.ndarray
    mask_amps: np.ndarray
    residual_energy: float
    orthogonality_index: float
    orthogonality_matrix: np.ndarray


def orthogonality(imfs, residual=None) -> tuple[float, np.ndarray]:
    """Scalar IO = sum_t sum_{j != k} C_j C_k / sum_t x^2 (x = sum of the components),
    and the pairwise matrix IO_jk = sum C_j C_k / (sum C_j^2 + sum C_k^2)."""
    C = _check_imfs(imfs)
    if residual is not None:
        C = np.column_stack([C, np.asarray(residual, float)])
    x = C.sum(axis=1)
    if not np.any(x):
        raise ValueError("orthogonality: the components sum to zero everywhere (zero signal)")
    gram = C.T @ C
    off = gram.sum() - np.trace(gram)
    io = float(abs(off) / (x @ x))
    d = np.diag(gram)
    pair = np.abs(gram) / (d[:, None] + d[None, :])
    np.fill_diagonal(pair, 0.0)
    return io, pair


def masked_emd(
    signal,
    dt,
    masks: Sequence[tuple[float, float]] | None = None,
    *,
    mirror: bool = True,
    mask_amp_mode: str = "abs",
    max_imfs: int = 6,
    nphases: int = 4,
    imf_opts: dict | None = None,
) -> EMDResult:
    """Masked sift with a different masking signal x_m sin(v_m t) for each IMF.

    The paper's mask amplitudes (0.075 to 0.42 for responses of peak ~0.1 to 0.4) only
    make sense in the signal's own units, so that is the default (``mask_amp_mode=
    "abs"``).

    Args:
        signal: 1-D real samples.
        dt: sampling interval (> 0).
        masks: ``[(x_m, v_m), ...]`` as in the paper's Table 3 (v_m angular,
            non-dimensional; converted to cycles per sample, v_m dt / 2 pi, for
            ``emd.sift.mask_sift``); None: automatic masks from
            ``emd.sift.iterated_mask_sift``.
        mirror: append the signal's mirror images on both sides before sifting and
            trim afterwards (emd itself pads only the extrema).
        mask_amp_mode: ``"abs"`` (x_m in signal units) or emd's ``"ratio_imf"`` /
            ``"ratio_sig"``.
        max_imfs: IMFs in automatic mode.
        nphases: masks of spread phases averaged per IMF.
        imf_opts: passed to emd's sifting (e.g. ``{"stop_method": "fixed",
            "max_iters": 5}``).

    Returns:
        An ``EMDResult``.

    Raises:
        ValueError: for a constant signal, a bad dt or bad masks.
    """
    emd = _emd()

    x, dt = _check_signal(signal, dt)
    if not np.any(x - x.mean()):
        raise ValueError("masked_emd: the signal is constant (zero everywhere after its mean): no IMFs to find")
    if mask_amp_mode not in ("abs", "ratio_imf", "ratio_sig"):
        raise ValueError(f"mask_amp_mode must be 'abs', 'ratio_imf' or 'ratio_sig', got {mask_amp_mode!r}")
    n = x.size
    xe = np.concatenate([x[::-1], x, x[::-1]]) if mirror else x
    off = n if mirror else 0
    if masks is not None:
        masks = _check_pairs(masks, "masks")
        for a, v in masks:
            if not (np.isfinite(a) and a >= 0 and np.isfinite(v) and 0 < v < np.pi / dt):
                raise ValueError(f"mask ({a}, {v}) needs x_m >= 0 and 0 < v_m < Nyquist {np.pi / dt:.4g}")
        amps = np.array([a for a, _ in masks])
        freqs = np.array([v * dt / (2 * np.pi) for _, v in masks])
        imf = emd.sift.mask_sift(xe, mask_amp=amps, mask_amp_mode=mask_amp_mode, mask_freqs=freqs,
                                 max_imfs=len(masks), nphases=nphases, imf_opts=imf_opts)
    else:
        imf, freqs = _iterated_sift(emd, xe, max_imfs, imf_opts)
        amps = np.full(len(freqs), np.nan)
    imf = np.asarray(imf)[off: off + n]
    residual = x - imf.sum(axis=1)
    residual_energy = float(residual @ residual / (x @ x))
    io, pair = orthogonality(imf, residual)
    return EMDResult(imfs=imf, residual=residual, mask_omegas=2 * np.pi * np.asarray(freqs) / dt,
                     mask_amps=np.asarray(amps), residual_energy=residual_energy,
                     orthogonality_index=io, orthogonality_matrix=pair)


def _iterated_sift(emd, x, max_imfs: int, imf_opts):
    """emd's automatic (iterated) mask sift with as many IMFs as the signal holds: a
    signal with too few oscillations for ``max_imfs`` makes emd's sift fail on
    non-finite masks, so fewer are tried, down to one."""
    last = None
    for k in range(int(max_imfs), 0, -1):
        try:
            return emd.sift.iterated_mask_sift(x, max_imfs=k, ret_mask_freq=True, seed=0, imf_opts=imf_opts)
        except (ValueError, FloatingPointError, np.linalg.LinAlgError) as e:
            last = e
    raise ValueError(f"masked_emd: emd's automatic mask sift found no IMF in this signal ({last}); give masks "
                     "explicitly") from None


# -- Hilbert spectra -------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class HilbertResult:
    """Instantaneous amplitude and angular frequency of each IMF ``[samples, imfs]``;
    ``frequency`` is NaN where the amplitude is below ``threshold`` times the IMF's
    largest amplitude (the paper zeroes those parts in Fig. 9)."""

    amplitude: np.ndarray
    frequency: np.ndarray
    mean_frequency: np.ndarray  # amplitude^2-weighted mean over the unmasked samples


def hilbert(imfs, dt, *, threshold: float = 0.05, trim: int = 0) -> HilbertResult:
    """Instantaneous amplitude and frequency of each IMF through
    ``emd.spectra.frequency_transform`` (Hilbert method), in angular units.

    Args:
        imfs: ``[samples, imfs]`` (e.g. ``EMDResult.imfs``).
        dt: sampling interval (> 0).
        threshold: frequencies where the amplitude is below this share of the IMF's
            largest are masked (NaN).
        trim: samples masked at each end (Hilbert end effects).

    Returns:
        A ``HilbertResult``.

    Raises:
        ValueError: for bad IMFs, dt, threshold or trim.
    """
    emd = _emd()

    imfs = _check_imfs(imfs)
    dt = _check_dt(dt)
    if not (np.isfinite(threshold) and 0 <= threshold < 1):
        raise ValueError(f"threshold must be in [0, 1), got {threshold!r}")
    if isinstance(trim, bool) or int(trim) != trim or trim < 0 or 2 * trim >= imfs.shape[0]:
        raise ValueError(f"trim must be an integer >= 0 and below half the samples ({imfs.shape[0]}), got {trim!r}")
    _, f_hz, amp = emd.spectra.frequency_transform(imfs, 1.0 / dt, "hilbert")
    omega = 2 * np.pi * f_hz
    keep = amp >= threshold * amp.max(axis=0, keepdims=True)
    if trim:
        keep[:trim] = False
        keep[-trim:] = False
    freq = np.where(keep, omega, np.nan)
    w = np.where(keep, amp**2, 0.0)
    mean = (w * np.nan_to_num(omega)).sum(axis=0) / np.maximum(w.sum(axis=0), 1e-300)
    return HilbertResult(amplitude=amp, frequency=freq, mean_frequency=mean)


def hilbert_huang(imfs, dt, *, omega_edges=None, n_bins: int = 200, threshold: float = 0.05):
    """Hilbert-Huang spectrum (time x frequency, summed over IMFs) through
    ``emd.spectra.hilberthuang``.

    Args:
        imfs: ``[samples, imfs]``.
        dt: sampling interval (> 0).
        omega_edges: angular-frequency bin edges (default ``n_bins`` bins up to the
            99.5th percentile of the instantaneous frequencies).
        n_bins: bins when ``omega_edges`` is not given.
        threshold: amplitudes below this share of each IMF's largest are dropped.

    Returns:
        ``(omega, t, power)``: bin centres, sample times, ``power[omega, t]``.

    Raises:
        ValueError: for bad IMFs, dt, bins or edges.
    """
    emd = _emd()

    imfs = _check_imfs(imfs)
    dt = _check_dt(dt)
    _, f_hz, amp = emd.spectra.frequency_transform(imfs, 1.0 / dt, "hilbert")
    amp = np.where(amp >= threshold * amp.max(axis=0, keepdims=True), amp, 0.0)
    if omega_edges is None:
        if isinstance(n_bins, bool) or int(n_bins) != n_bins or n_bins < 1:
            raise ValueError(f"n_bins must be an integer >= 1, got {n_bins!r}")
        top = np.nanpercentile(2 * np.pi * f_hz, 99.5)
        omega_edges = np.linspace(0, top, int(n_bins) + 1)
    omega_edges = np.asarray(omega_edges, dtype=float)
    if omega_edges.ndim != 1 or omega_edges.size < 2 or not np.all(np.diff(omega_edges) > 0):
        raise ValueError("omega_edges must be 1-D, increasing, with at least 2 values")
    edges_hz = np.asarray(omega_edges) / (2 * np.pi)
    _, spec = emd.spectra.hilberthuang(f_hz, amp, edges=edges_hz, sum_time=False, sample_rate=1.0 / dt)
    centres = 0.5 * (omega_edges[1:] + omega_edges[:-1])
    return centres, dt * np.arange(imfs.shape[0]), np.asarray(spec)


# -- the paper's analysis of one response ---------------------------------------------

# Table 3 of the paper: masking signals (x_m, v_m) for the IMFs of (a) the beam at its
# edge and (b) the NES.
TABLE3_BEAM = [(0.075, 150.0), (0.175, 70.0), (0.125, 50.0), (0.1, 40.0), (0.125, 25.0)]
TABLE3_NES = [(0.42, 60.0), (0.12, 35.0), (0.3, 22.0)]

SIGNALS = {"relative": "delta", "edge": "w_left", "nes": "w_s"}


def response_signal(samples, which: str = "relative") -> np.ndarray:
    """``relative``: w(xs) - w_s (the NES stretch, paper Fig. 7), ``edge``: the beam at
    x = -1/2 (another structure: its first named point), ``nes``: the NES displacement."""
    if which not in SIGNALS:
        raise ValueError(f"signal must be one of {sorted(SIGNALS)}, got {which!r}")
    if which == "edge" and "x1" not in getattr(samples, "point_names", ("x1",)):
        names = [n for n in samples.point_names if n]
        if not names:
            raise ValueError("signal 'edge': the structure has no named point to follow")
        return np.asarray(samples.at(names[0]))
    return np.asarray(getattr(samples, SIGNALS[which]))


def analyze_response(samples, omega_linear=None, *, signal: str = "relative",
                     masks_beam=TABLE3_BEAM, masks_nes=TABLE3_NES, n_per_band: int = 60) -> dict:
    """The paper's Fig. 7-9 analysis of a sampled response: band-split WT of
    ``signal``, masked EMD of the beam edge and of the NES, their instantaneous
    frequencies. The WTs of the edge and NES signals (Fig. 9) are left to
    ``nesjax.plots.plot_fig9``, which computes them.

    Args:
        samples: ``Solution.samples`` of the paper's beam.
        omega_linear: the linear frequencies, drawn as references in the figures.
        signal: ``"relative"`` (the NES stretch, Fig. 7), ``"edge"`` (the beam at
            x = -1/2) or ``"nes"`` (the NES displacement).
        masks_beam: masks for the edge signal (Table 3a; None: automatic).
        masks_nes: masks for the NES signal (Table 3b; None: automatic).
        n_per_band: wavelet grid points per band.

    Returns:
        A dict: ``wt``, ``emd_beam``, ``emd_nes``, ``hilbert_beam``, ``hilbert_nes``,
        ``dominant_frequencies``, ``orthogonality_index`` and ``residual_energy`` (per
        signal), ``dt``, ``signal``, ``omega_linear``.
    """
    t = np.asarray(samples.t)
    dt = float(t[1] - t[0])
    x = response_signal(samples, signal)
    wt = cwt(x, dt, n_per_band=n_per_band)
    edge, nes = response_signal(samples, "edge"), response_signal(samples, "nes")
    emd_beam = masked_emd(edge, dt, masks=masks_beam)
    emd_nes = masked_emd(nes, dt, masks=masks_nes)
    trim = int(0.05 / dt)
    return {
        "dt": dt,
        "signal": signal,
        "wt": wt,
        "emd_beam": emd_beam,
        "emd_nes": emd_nes,
        "hilbert_beam": hilbert(emd_beam.imfs, dt, trim=trim),
        "hilbert_nes": hilbert(emd_nes.imfs, dt, trim=trim),
        "omega_linear": None if omega_linear is None else np.asarray(omega_linear),
        "dominant_frequencies": dominant_frequencies(x, dt),
        "orthogonality_index": {"beam": emd_beam.orthogonality_index, "nes": emd_nes.orthogonality_index},
        "residual_energy": {"beam": emd_beam.residual_energy, "nes": emd_nes.residual_energy},
    }
