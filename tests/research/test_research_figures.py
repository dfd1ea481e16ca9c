"""Figs. 3 and 4 against their closed forms; the `figures` command end to end (short)."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from cram_teleop import cli
from cram_teleop.research import figures

LMAX, M0 = figures.LAMBDA_MAX, figures.THRESHOLD


@pytest.fixture(scope="module")
def omega():
    return figures.omega_grid()


def test_fig3_curves_are_the_closed_forms(omega):
    c = figures.fig3_curves(omega)
    w = omega
    np.testing.assert_allclose(c["harmonic_isotropy"], 9 * w / ((1 + 2 * w) * (w + 2)), atol=1e-12)
    np.testing.assert_allclose(c["lci"], np.sqrt(w), atol=1e-12)
    np.testing.assert_allclose(c["isotropy"], np.cbrt(w) * 3 / (w + 2), atol=1e-12)
    assert c["harmonic_isotropy"][0] == 0.0 and c["lci"][-1] == pytest.approx(1.0)
    # Δ_H is linear at the singularity with slope m²/2 = 9/2; LCI and Δ are not
    k = np.searchsorted(w, 1e-6)
    assert c["harmonic_isotropy"][k] / w[k] == pytest.approx(4.5, rel=1e-5)
    assert c["lci"][k] / w[k] > 100 and c["isotropy"][k] / w[k] > 100


def test_fig4_curves_are_the_closed_form_of_the_determinant(omega):
    curves, lambdas = figures.fig4_curves(omega)
    for name in figures.FIG3_MEASURES:
        lam = lambdas[name]
        assert np.all((lam >= 0) & (lam <= LMAX))
        np.testing.assert_allclose(curves[name], 1 / ((omega + lam) * (1 + lam) ** 2), rtol=1e-9)
    assert math.isinf(curves["undamped"][0])
    np.testing.assert_allclose(curves["undamped"][1:], 1 / omega[1:], rtol=1e-9)


def test_fig4_peaks(omega):
    curves, _ = figures.fig4_curves(omega)
    pk = figures.peaks(omega, curves)
    # Δ_H: at ω₁ → 0, λ → λ_max: 1 / (λ_max (1 + λ_max)²)
    assert pk["harmonic_isotropy"].value == pytest.approx(1 / (LMAX * (1 + LMAX) ** 2), rel=1e-12)
    assert pk["harmonic_isotropy"].omega == 0.0
    # LCI: λ = 0 at ω₁ = M₀², where 1/ω₁ = 1/M₀² = 100
    assert pk["lci"].value == pytest.approx(1 / M0**2, rel=1e-6)
    assert pk["lci"].omega == pytest.approx(M0**2, rel=1e-3)
    closed = figures.fig4_peak_closed_forms()
    assert closed["lci"][0] == pytest.approx(1 / M0**2)
    assert closed["harmonic_isotropy"][0] == pytest.approx(pk["harmonic_isotropy"].value)
    # Δ damps too late: its peak is 1/ω₁ where Δ = M₀
    onset = figures.damping_onsets()
    assert pk["isotropy"].value == pytest.approx(1 / onset["isotropy"], rel=1e-3)
    assert pk["harmonic_isotropy"].value < pk["lci"].value < pk["isotropy"].value
    # Δ_H = M₀ where 9ω/((1+2ω)(ω+2)) = M₀
    w = onset["harmonic_isotropy"]
    assert 9 * w / ((1 + 2 * w) * (w + 2)) == pytest.approx(M0, rel=1e-9)


def test_figures_command_short_session(tmp_path, capsys):
    out = tmp_path / "figs"
    assert cli.main(["figures", "--out", str(out), "--duration", "1.0"]) == 0
    for name in ("fig3_measures", "fig4_damping", "fig6_session", "fig7_measures"):
        png = out / f"{name}.png"
        assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (out / "figures.md").read_text()
    assert "| Δ_H | 48.0584 | 0 | 48.0584 at ω₁ = 0 |" in md
    assert "| LCI | 100.0000 | 0.01 |" in md
    rows = re.findall(r"\| (LCI|Δ|Δ_H) \| ([\d.]+) \| ([\d.]+) \| (\d+) of (\d+) \|", md)
    assert [r[0] for r in rows] == ["LCI", "Δ", "Δ_H"]
    assert all(int(r[4]) == 500 for r in rows)  # 1 s at 500 Hz
    # the session starts at the straight, singular pose: every measure starts at 0
    assert all(float(r[1]) == 0.0 for r in rows)
    assert "figures.md" in capsys.readouterr().out
