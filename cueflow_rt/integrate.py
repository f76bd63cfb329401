"""Steered sampling of an action chunk: the runtime's entry to the Rust integrator.

Conventions (docs/design.md, "Time convention"): noise at ``tau = 1``, actions at
``tau = 0``, ``tau_k = 1 - k/N``, ``dtau = -1/N``. Each step is
``A += dtau * (v * (1 + s*gamma) + s*beta)`` with
``s = strength[b] * step_weights[k] * mask[b, h]``.

Aliasing rule: the Rust step releases the GIL and writes the chunk in place, so nothing may touch
that array from another thread while a step runs. :func:`sample_chunk` integrates a private copy
of the noise, hands the field that copy for reading only, and returns it when the loop is done;
the field must not keep a reference to it or write to it.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from cueflow_rt import _rust

F32Array = npt.NDArray[np.float32]
FieldOutput = F32Array | tuple[F32Array, F32Array | None, F32Array | None]
VelocityField = Callable[[F32Array, float], FieldOutput]
"""``field(chunk, tau) -> velocity`` or ``(velocity, gamma, beta)``; float32, C-contiguous."""


def sample_chunk(
    noise: npt.ArrayLike,
    num_steps: int,
    field: VelocityField,
    *,
    mask: npt.ArrayLike | None = None,
    strength: float | npt.ArrayLike | None = None,
    step_weights: npt.ArrayLike | None = None,
) -> F32Array:
    """Integrate ``noise`` (B, H, D) to an action chunk; ``noise`` itself is left unchanged.

    ``mask`` is (H,) or (B, H) in [0, 1] (0 = no modulation, e.g. frozen real-time-chunking
    positions); ``strength`` is a float or (B,); ``step_weights`` is (N,).
    """
    return _rust.integrate(
        _as_f32(noise),
        num_steps,
        field,
        mask=None if mask is None else _as_f32(mask),
        strength=strength if strength is None or isinstance(strength, float) else _as_f32(strength),
        step_weights=None if step_weights is None else _as_f32(step_weights),
    )


def _as_f32(x: npt.ArrayLike) -> F32Array:
    return np.ascontiguousarray(x, dtype=np.float32)
