"""The paper's three claims about Δ_H damping, judged on the numbers of a damping comparison
(`compare.run_comparison`): the result's data and the rules (`evaluate_claims`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from cram_teleop.research.scenarios import Scenario


@dataclass
class ComparisonResult:
    """Metrics per method: `overall` (pooled) and `per_scenario`, for both comparisons."""

    scenarios: list[Scenario]
    damping: list[dict]
    null_space: list[dict]
    W: tuple
    wall_s: float
    duration_cut_s: float | None
    claims: list[dict] = field(default_factory=list)


# --- the paper's claims --------------------------------------------------------------------


def near_peak(row: dict, near: Sequence[str]) -> float | None:
    """The peak IK joint speed of a method over the near-singular scenarios."""
    vals = [row["per_scenario"][n]["ik_speed_peak"] for n in near]
    vals = [v for v in vals if v is not None]
    return max(vals) if vals else None


def row_of(rows: list[dict], key: str) -> dict | None:
    return next((r for r in rows if r["key"] == key), None)


FAR = ("mid",)
"""Scenarios that stay away from singularities (the others pass close to them)."""


def evaluate_claims(result: ComparisonResult) -> list[dict]:
    """The paper's three claims about Δ_H damping, judged on the numbers.

    Rules (stated in the report):

    1. lower peak velocity commands than the LCI and Δ: the peak IK joint speed pooled over
       the near-singular scenarios is lower with Δ_H than with each of the two (by more
       than 1 %; within 1 % counts as a tie, which does not confirm the claim);
    2. damps only near singularities: with Δ_H, at most 5 % of the ticks of the
       well-conditioned scenario are damped, more than 5 % of each near-singular one, and
       no more than with the LCI away from singularities;
    3. faster convergence than constant damping: against each constant λ, Δ_H converges
       after more of the common steps faster than slower, and after no fewer steps.

    Returns:
        [{"claim", "holds" (True / False / None when it cannot be judged), "evidence"}].
    """
    d = result.damping
    names = [s.name for s in result.scenarios]
    far = [n for n in names if n in FAR]
    near = [n for n in names if n not in FAR]
    h, lci, iso = (row_of(d, k) for k in ("harmonic_isotropy", "lci", "isotropy"))
    consts = [r for r in d if r["key"].startswith("constant")]
    claims = []

    if not (h and lci and iso and near):
        claims.append(
            {
                "claim": "Δ_H gives lower peak velocity commands than the LCI and Δ",
                "holds": None,
                "evidence": "needs the Δ_H, LCI and Δ runs on a near-singular scenario",
            }
        )
    else:
        hv, lv, iv = (near_peak(r, near) for r in (h, lci, iso))
        holds = None
        if None not in (hv, lv, iv):
            holds = bool(hv < 0.99 * lv and hv < 0.99 * iv)
        per = "; ".join(
            f"{n}: Δ_H {fmt(h['per_scenario'][n]['ik_speed_peak'])}, LCI "
            f"{fmt(lci['per_scenario'][n]['ik_speed_peak'])}, Δ "
            f"{fmt(iso['per_scenario'][n]['ik_speed_peak'])}"
            for n in near
        )
        hc, lc, ic = (r["overall"]["speed_peak"] for r in (h, lci, iso))
        claims.append(
            {
                "claim": "Δ_H gives lower peak velocity commands than the LCI and Δ",
                "holds": holds,
                "evidence": f"peak IK joint speed near singularities [rad/s]: Δ_H {fmt(hv)}, "
                f"LCI {fmt(lv)}, Δ {fmt(iv)} ({per}); as commanded, after the controller's "
                f"limits, over all scenarios: Δ_H {fmt(hc)}, LCI {fmt(lc)}, Δ {fmt(ic)}",
            }
        )
    if not (h and far and near):
        claims.append(
            {
                "claim": "Δ_H damps only near singularities (selectivity)",
                "holds": None,
                "evidence": "needs the Δ_H run on the mid scenario and a near-singular one",
            }
        )
    else:
        share = {n: h["per_scenario"][n]["damped_share"] for n in names}
        lci_far = lci["per_scenario"][far[0]]["damped_share"] if lci else None
        holds = bool(
            share[far[0]] <= 0.05
            and all(share[n] > 0.05 for n in near)
            and (lci_far is None or share[far[0]] <= lci_far)
        )
        others = [
            f"{r['method']} {r['per_scenario'][far[0]]['damped_share'] * 100:.1f} %"
            for r in d
            if r["key"] in ("lci", "isotropy", "whim")
        ]
        claims.append(
            {
                "claim": "Δ_H damps only near singularities (selectivity)",
                "holds": holds,
                "evidence": "share of ticks with λ > 0 under Δ_H: "
                + ", ".join(f"{n} {share[n] * 100:.1f} %" for n in names)
                + (f"; on {far[0]} with {', '.join(others)}" if others else ""),
            }
        )
    for where, key, unit in (
        ("in the controller", "converge_times_s", "s"),
        ("in the IK iteration alone", "ik_iterations", "iterations"),
    ):
        claim = f"Δ_H converges faster than constant damping ({where})"
        if not (h and consts):
            claims.append(
                {"claim": claim, "holds": None, "evidence": "needs the Δ_H and constant-λ runs"}
            )
            continue
        ht = h["overall"][key]
        verdicts, parts = [], []
        for c in consts:
            ct = c["overall"][key]
            both = [(a, b) for a, b in zip(ht, ct, strict=True) if a is not None and b is not None]
            faster = sum(a < b for a, b in both)
            slower = sum(a > b for a, b in both)
            hn, cn = sum(a is not None for a in ht), sum(b is not None for b in ct)
            verdicts.append(faster > slower and hn >= cn)
            gain = [b - a for a, b in both]
            parts.append(
                f"against {c['method']}: faster after {faster}, slower after {slower} of "
                f"{len(both)} steps both converged (mean gain "
                f"{fmt(float(np.mean(gain)) if gain else None)} {unit}), converged {hn} vs {cn}"
                f" of {len(ht)} steps"
            )
        claims.append(
            {"claim": claim, "holds": all(verdicts) if ht else None, "evidence": "; ".join(parts)}
        )
    return claims


def fmt(x, digits: int = 3) -> str:
    return "—" if x is None else f"{x:.{digits}g}"
