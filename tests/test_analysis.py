"""Synthetic checks of the time-frequency layer (closed-form signals)."""

import numpy as np
import pytest

from nesjax import analysis as A

DT = 1e-3
T = np.arange(0.0, 20.0, DT)
CORE = slice(T.size // 5, 4 * T.size // 5)  # away from the edges


def test_spectrum_and_bands_two_tones():
    x = np.sin(10 * T) + 0.5 * np.sin(120 * T)
    omega, amp = A.amplitude_spectrum(x, DT)
    peaks = A.dominant_frequencies(x, DT)
    np.testing.assert_allclose(peaks, [10, 120], rtol=0.01)
    assert amp[np.argmin(np.abs(omega - 10))] == pytest.approx(1.0, rel=0.1)
    bands = A.split_bands(x, DT)
    assert len(bands) == 2 and bands[0][1] == pytest.approx(np.sqrt(10 * 120), rel=0.02)


def test_wavelet_ridges_two_tones_within_1_percent():
    x = np.sin(10 * T) + 0.5 * np.sin(120 * T)
    wt = A.cwt(x, DT)
    for band, w0, amp in ((0, 10.0, 1.0), (1, 120.0, 0.5)):
        ridge = wt.ridge(band)[CORE]
        assert np.max(np.abs(ridge / w0 - 1)) < 0.01
        lo, hi = wt.bands[band]
        sel = (wt.omega >= lo) & (wt.omega <= hi)
        # amplitude normalisation: a sinusoid of amplitude A shows A on its ridge
        assert np.median(wt.amplitude[sel][:, CORE].max(axis=0)) == pytest.approx(amp, rel=0.02)
    # the cone of influence: low frequencies are affected longer near the edges
    assert wt.coi[10] > wt.coi[T.size // 2]


def test_wavelet_scale_frequency_is_analytic():
    """A tone exactly on the grid peaks on that grid line, at any centre frequency."""
    for c in (2.0, 6.0):
        wt = A.cwt(np.cos(50 * T), DT, omegas=np.linspace(30, 70, 81), bands=[(30, 70)], centre=[c])
        assert np.median(wt.ridge()[CORE]) == pytest.approx(50.0, rel=2e-3)


def test_wavelet_tracks_a_chirp_within_2_percent():
    w0, k = 20.0, 4.0
    x = np.sin(w0 * T + 0.5 * k * T**2)
    wt = A.cwt(x, DT, bands=[(10, 120)])
    sl = slice(T.size // 10, 9 * T.size // 10)
    assert np.max(np.abs(wt.ridge()[sl] / (w0 + k * T[sl]) - 1)) < 0.02


def test_masked_emd_separates_close_tones():
    lo, hi = 40.0, 70.0
    x = np.sin(lo * T) + np.sin(hi * T)
    # plain EMD mixes them: its first IMF holds most of the lower tone too
    import emd

    plain = emd.sift.sift(x, max_imfs=2)
    s_lo = np.sin(lo * T)
    assert plain[:, 0] @ s_lo / (s_lo @ s_lo) > 0.5
    res = A.masked_emd(x, DT, masks=[(4.0, 1.3 * hi), (0.0, lo / 3)], nphases=8,
                       imf_opts={"stop_method": "fixed", "max_iters": 5})
    assert res.imfs.shape == (T.size, 2)
    h = A.hilbert(res.imfs, DT, trim=500)
    np.testing.assert_allclose(h.mean_frequency, [hi, lo], rtol=0.02)
    assert res.orthogonality_index <= 0.05
    assert res.residual_energy <= 0.01  # two tones, two IMFs: almost nothing left over
    assert res.orthogonality_matrix.shape == (3, 3)


def test_masked_emd_automatic_mode():
    x = np.sin(10 * T) + 0.5 * np.sin(120 * T)
    res = A.masked_emd(x, DT, max_imfs=3)
    h = A.hilbert(res.imfs, DT, trim=500)
    assert np.any(np.abs(h.mean_frequency / 120 - 1) < 0.05)
    assert np.any(np.abs(h.mean_frequency / 10 - 1) < 0.05)


def test_orthogonality_index_closed_form():
    a, b = np.sin(10 * T), np.sin(10 * T)
    io, pair = A.orthogonality(np.column_stack([a, b]))
    assert io == pytest.approx(0.5, rel=1e-12)  # 2 sum(a b) / sum((a + b)^2) = 2/4
    assert pair[0, 1] == pytest.approx(0.5)


def test_hilbert_huang_spectrum_peaks_at_the_tone():
    x = np.sin(50 * T)[:, None]
    omega, t, spec = A.hilbert_huang(x, DT, omega_edges=np.linspace(0, 100, 101))
    assert spec.shape == (100, T.size)
    assert omega[np.argmax(spec[:, CORE].sum(axis=1))] == pytest.approx(50, abs=1.0)


@pytest.mark.parametrize("bad", [np.zeros(5), np.full(100, np.nan), np.zeros((10, 10))])
def test_bad_signals_rejected(bad):
    with pytest.raises(ValueError):
        A.cwt(bad, DT)


def test_bad_masks_and_dt_rejected():
    x = np.sin(10 * T)
    with pytest.raises(ValueError, match="mask"):
        A.masked_emd(x, DT, masks=[(0.1, -5.0)])
    with pytest.raises(ValueError, match="dt"):
        A.cwt(x, 0.0)
    with pytest.raises(ValueError, match="band"):
        A.cwt(x, DT, bands=[(50.0, 10.0)])


@pytest.mark.slow
def test_paper_case_analysis_content():
    """The Fig. 6 case (~20 000 samples; its analysis time is in
    benchmarks/bench_analysis.py): the WT holds high frequencies early (t < 2) and
    the first linear mode late; the Table 3 masks leave little in the residual."""
    from nesjax import Params, natural_frequencies, simulate

    sol = simulate(Params(), n_samples=20001)
    x = np.asarray(sol.samples.delta)  # w(xs) - w_s
    report = A.analyze_response(sol.samples, natural_frequencies(Params()))
    assert 0 < report["residual_energy"]["beam"] < 0.25 and 0 < report["residual_energy"]["nes"] < 0.25
    wt = report["wt"]
    w1 = float(natural_frequencies(Params())[0])
    early = wt.ridge()[(wt.t > 0.2) & (wt.t < 2.0)]
    late = wt.ridge()[(wt.t > 8) & (wt.t < 16)]
    assert np.median(early) > 2 * w1  # high-frequency capture first
    assert abs(np.median(late) / w1 - 1) < 0.1  # then near the first linear mode
    assert x.shape == (20001,)


def test_importing_emd_through_nesjax_leaves_the_process_logging_alone():
    """emd's import runs logging.config.dictConfig(disable_existing_loggers=True):
    every logger already made is silenced and every handler closed (a test run's
    captured stderr with it). Through nesjax it is not (a fresh process: emd is not
    imported yet)."""
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent("""
        import io, logging
        import numpy as np
        stream = io.StringIO()
        mine = logging.getLogger("user.app")
        mine.addHandler(logging.StreamHandler(stream))
        from nesjax.analysis import masked_emd
        t = np.linspace(0, 1, 2001)
        masked_emd(np.sin(2 * np.pi * 50 * t), dt=t[1], masks=[(0.5, 50.0)])
        mine.warning("still here")
        assert not mine.disabled and not stream.closed and "still here" in stream.getvalue()
        assert not logging.getLogger("emd").handlers
        print("ok")
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-2000:]


def test_emd_warnings_reach_the_log_not_stdout(capsys, caplog):
    """emd binds a stdout handler at import: its warnings would land in JSON printed on
    stdout, and fail once that (captured) stream is closed."""
    import logging

    from nesjax.analysis import masked_emd

    t = np.linspace(0, 1, 2001)
    masked_emd(np.sin(2 * np.pi * 50 * t), dt=t[1], masks=[(0.5, 50.0)])
    with caplog.at_level(logging.WARNING):
        logging.getLogger("emd.sift").warning("a warning of emd's")
    assert capsys.readouterr().out == ""
    assert "a warning of emd's" in caplog.text
    assert not logging.getLogger("emd").handlers
