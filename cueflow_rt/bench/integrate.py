"""Benchmark: the steered Euler step and a 10-step loop, Rust vs numpy vs torch, side by side.

``cueflow bench integrate`` (or ``python -m cueflow_rt.bench.integrate``). The field in the loop
returns precomputed arrays, so the figures are the integrator's own cost, not a policy's. All
three implementations are timed in one run, interleaved, and the table prints the ratios.
"""

from __future__ import annotations

import argparse
import timeit
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from cueflow_rt import _rust

SHAPES = [(1, 50, 32), (1, 16, 7)]
NUM_STEPS = 10
DTAU = np.float32(-1.0 / NUM_STEPS)


def numpy_step(a: np.ndarray, v: np.ndarray, g: np.ndarray, b: np.ndarray) -> None:
    a += DTAU * (v * (1 + g[:, None, :]) + b[:, None, :])


def numpy_loop(noise: np.ndarray, v: np.ndarray, g: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = noise.copy()
    for _ in range(NUM_STEPS):
        numpy_step(a, v, g, b)
    return a


def candidates(shape: tuple[int, int, int]) -> dict[str, dict[str, Callable[[], object]]]:
    # torch loads when the benchmark runs, not when `cueflow bench` lists or helps.
    import torch

    rng = np.random.default_rng(0)
    b, _, d = shape
    a, v = (rng.standard_normal(shape).astype(np.float32) for _ in range(2))
    g, beta = ((0.1 * rng.standard_normal((b, d))).astype(np.float32) for _ in range(2))
    ta, tv = torch.from_numpy(a.copy()), torch.from_numpy(v)
    tg, tb = torch.from_numpy(g)[:, None, :], torch.from_numpy(beta)[:, None, :]
    dtau = float(DTAU)

    def torch_step() -> None:
        ta.add_(dtau * (tv * (1 + tg) + tb))

    def torch_loop() -> object:
        x = torch.from_numpy(a).clone()
        for _ in range(NUM_STEPS):
            x.add_(dtau * (tv * (1 + tg) + tb))
        return x

    rust_a = a.copy()
    numpy_a = a.copy()
    return {
        "step": {
            "rust": lambda: _rust.euler_step(rust_a, v, g, beta, dtau=dtau),
            "numpy": lambda: numpy_step(numpy_a, v, g, beta),
            "torch": torch_step,
        },
        f"{NUM_STEPS}-step loop": {
            "rust": lambda: _rust.integrate(a, NUM_STEPS, lambda x, t: (v, g, beta)),
            "numpy": lambda: numpy_loop(a, v, g, beta),
            "torch": torch_loop,
        },
    }


def measure(fns: dict[str, Callable[[], object]], number: int, repeat: int) -> dict[str, float]:
    """Best-of-`repeat` microseconds per call, the implementations interleaved per repeat."""
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(repeat):
        for name, fn in fns.items():
            seconds = timeit.timeit(fn, number=number) / number
            best[name] = min(best[name], seconds * 1e6)
    return best


@dataclass(frozen=True)
class IntegrateRow:
    """One shape and call ("step" or the loop): best microseconds per implementation."""

    shape: tuple[int, int, int]
    what: str
    us: dict[str, float]  # implementation ("rust", "numpy", "torch") -> µs per call

    @property
    def numpy_over_rust(self) -> float:
        return self.us["numpy"] / self.us["rust"]

    @property
    def torch_over_rust(self) -> float:
        return self.us["torch"] / self.us["rust"]


def run(number: int = 2000, repeat: int = 15) -> list[IntegrateRow]:
    # torch loads when the benchmark runs, not when `cueflow bench` lists or helps.
    import torch

    torch.set_num_threads(1)
    rows: list[IntegrateRow] = []
    for shape in SHAPES:
        for what, fns in candidates(shape).items():
            us = measure(fns, number if what == "step" else number // 10, repeat)
            rows.append(IntegrateRow(shape, what, us))
    return rows


def format_table(rows: list[IntegrateRow]) -> str:
    lines = [
        "| shape | what | rust µs | numpy µs | torch µs | numpy/rust | torch/rust |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        us = r.us
        lines.append(
            f"| {r.shape} | {r.what} | {us['rust']:.2f} | {us['numpy']:.2f} | "
            f"{us['torch']:.2f} | {r.numpy_over_rust:.1f}x | {r.torch_over_rust:.1f}x |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cueflow bench integrate", description=__doc__)
    parser.add_argument("--number", type=int, default=2000, help="calls per timing sample")
    parser.add_argument("--repeat", type=int, default=15, help="timing samples per implementation")
    args = parser.parse_args(argv)
    print(format_table(run(args.number, args.repeat)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
