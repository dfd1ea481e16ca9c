"""Benchmark of the manipulability measures against the naive eigvalsh formula.

Times `cram_teleop.core.measures` and, in the same run on the same inputs, a peer: the textbook
implementation that calls `np.linalg.eigvalsh` on J Jᵀ and evaluates eq. (17) (or eq. 18, or
central finite differences of it for the gradient). Single blocks are timed call by call with
`time.perf_counter_ns`; batches call by call over a stack. Prints the median and p99 per call
in µs, blocks per second, and the largest difference between the two implementations.

BLAS and OpenMP are pinned to one thread before numpy is imported, as in the control loop.

    python bench/bench_measures.py [--repeats 20000] [--batch 100000] [--batch-repeats 30]
"""

from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"
os.environ["OPENBLAS_NUM_THREADS"] = "1"

import argparse
import gc
import platform
import time
from collections.abc import Callable

import numpy as np

from cram_teleop.core import measures
from cram_teleop.core.configurations import cram_configurations

W_PEG = cram_configurations().weights("peg_in_hole").matrix  # the task ellipsoid of eq. (19)


def naive_harmonic(J: np.ndarray) -> float | np.ndarray:
    """Δ_H, eq. (17), from np.linalg.eigvalsh of J Jᵀ (the peer)."""
    w = np.linalg.eigvalsh(J @ np.swapaxes(J, -1, -2))
    return w.shape[-1] ** 2 / (w.sum(axis=-1) * (1.0 / w).sum(axis=-1))


def naive_whim(J: np.ndarray, W: np.ndarray) -> float:
    """Δ_W, eq. (18), from np.linalg.inv of J Jᵀ (the peer)."""
    A = J @ J.T
    return float(np.trace(W) ** 2 / (np.trace(W @ W @ np.linalg.inv(A)) * np.trace(A)))


def naive_gradient(J: np.ndarray, dJ: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """∂Δ_H/∂q by central differences of `naive_harmonic` along each dJ_i (the peer)."""
    return np.array([(naive_harmonic(J + h * E) - naive_harmonic(J - h * E)) / (2 * h) for E in dJ])


def time_calls(fn: Callable[[], object], repeats: int) -> np.ndarray:
    """Wall time of each of `repeats` calls [ns], after a warm-up, with the GC off."""
    for _ in range(min(repeats, 200)):
        fn()
    samples = np.empty(repeats, dtype=np.int64)
    gc.disable()
    try:
        for i in range(repeats):
            t0 = time.perf_counter_ns()
            fn()
            samples[i] = time.perf_counter_ns() - t0
    finally:
        gc.enable()
    return samples


def report(case: str, impl: str, samples_ns: np.ndarray, blocks: int) -> None:
    """One row: median and p99 per call [µs] and throughput [blocks/s]."""
    median, p99 = np.percentile(samples_ns, [50, 99]) / 1e3
    rate = blocks / (median * 1e-6)
    print(f"{case:<34} {impl:<8} {median:>12.2f} {p99:>12.2f} {rate:>14,.0f}")


def main(
    repeats: int = 20_000, batch: int = 100_000, batch_repeats: int = 30, seed: int = 0
) -> None:
    """Run every case and print the table.

    Args:
        repeats: calls timed per single-block case.
        batch: blocks in the batched case.
        batch_repeats: calls timed for the batched case.
        seed: seed of the random Jacobians.
    """
    rng = np.random.default_rng(seed)
    J3 = rng.standard_normal((3, 11))
    J6 = rng.standard_normal((6, 12))
    dJ3 = rng.standard_normal((11, 3, 11))
    Js = rng.standard_normal((batch, 3, 11))

    cases = [
        (
            "Δ_H, one 3×11 block",
            1,
            lambda: measures.harmonic_isotropy(J3),
            lambda: naive_harmonic(J3),
            repeats,
        ),
        (
            f"Δ_H, stack of {batch:,} 3×11",
            batch,
            lambda: measures.harmonic_isotropy(Js),
            lambda: naive_harmonic(Js),
            batch_repeats,
        ),
        (
            "Δ_H, one 6×12 block",
            1,
            lambda: measures.harmonic_isotropy(J6),
            lambda: naive_harmonic(J6),
            repeats,
        ),
        (
            "Δ_W, one 3×11 block, W = (1,1,10)",
            1,
            lambda: measures.whim(J3, W_PEG),
            lambda: naive_whim(J3, W_PEG),
            repeats // 4,
        ),
        (
            "∂Δ_H/∂q, one 3×11 block, k = 11",
            1,
            lambda: measures.harmonic_isotropy_gradient(J3, dJ3),
            lambda: naive_gradient(J3, dJ3),
            repeats // 20,
        ),
    ]
    print(
        f"numpy {np.__version__}, Python {platform.python_version()}, {platform.machine()}, "
        f"{os.cpu_count()} CPUs, load average at the start {os.getloadavg()[0]:.1f}"
    )
    overhead = np.median(time_calls(lambda: None, repeats)) / 1e3
    print(f"timer + call overhead, included below: {overhead:.2f} µs per call")
    print(f"{'case':<34} {'impl':<8} {'median µs':>12} {'p99 µs':>12} {'blocks/s':>14}")
    for case, blocks, ours, peer, n in cases:
        difference = np.max(np.abs(np.asarray(ours(), dtype=float) - np.asarray(peer())))
        report(case, "cram", time_calls(ours, n), blocks)
        report(case, "peer", time_calls(peer, n), blocks)
        print(f"{'':<34} max |cram - peer| = {difference:.1e}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20_000)
    parser.add_argument("--batch", type=int, default=100_000)
    parser.add_argument("--batch-repeats", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    main(**vars(parser.parse_args()))
