"""The steered Euler integrator against a torch float32 reference and closed-form flows."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import torch

from cueflow_rt import ArrayLayoutError, CueflowError, NonFiniteError, _rust
from cueflow_rt.integrate import sample_chunk

# Covers the tiled path (D <= 256), the row path for long rows (D > 256) and batches.
SHAPES = [(1, 50, 32), (1, 16, 7), (4, 10, 7), (3, 1, 1), (2, 8, 5), (8, 50, 14), (2, 3, 300)]


def torch_step(
    a: np.ndarray,
    v: np.ndarray,
    gamma: np.ndarray,
    beta: np.ndarray,
    dtau: float,
    scale: np.ndarray,
) -> np.ndarray:
    """`a + dtau * (v * (1 + s*gamma) + s*beta)` in torch float32; `scale` is (B, H)."""
    t = {k: torch.from_numpy(x) for k, x in dict(a=a, v=v, g=gamma, b=beta).items()}
    if t["g"].dim() == 2:
        t["g"], t["b"] = t["g"][:, None, :], t["b"][:, None, :]
    s = torch.from_numpy(scale)[:, :, None]
    return (t["a"] + np.float32(dtau) * (t["v"] * (1 + s * t["g"]) + s * t["b"])).numpy()


def random_case(
    rng: np.random.Generator, shape: tuple[int, int, int], per_position: bool
) -> dict[str, np.ndarray]:
    b, _, d = shape
    mod_shape = shape if per_position else (b, d)
    f32 = np.float32
    return {
        "a": rng.standard_normal(shape).astype(f32),
        "v": rng.standard_normal(shape).astype(f32),
        "gamma": (0.3 * rng.standard_normal(mod_shape)).astype(f32),
        "beta": (0.3 * rng.standard_normal(mod_shape)).astype(f32),
    }


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("per_position", [False, True])
def test_step_matches_torch_reference(shape: tuple[int, int, int], per_position: bool) -> None:
    rng = np.random.default_rng(hash((shape, per_position)) % 2**32)
    for _ in range(5):
        c = random_case(rng, shape, per_position)
        expected = torch_step(
            c["a"], c["v"], c["gamma"], c["beta"], -0.1, np.ones(shape[:2], np.float32)
        )
        a = c["a"].copy()
        _rust.euler_step(a, c["v"], c["gamma"], c["beta"], dtau=-0.1)
        np.testing.assert_allclose(a, expected, rtol=0, atol=1e-6)


@pytest.mark.parametrize("shape", SHAPES)
def test_mask_and_strength_match_torch_reference(shape: tuple[int, int, int]) -> None:
    rng = np.random.default_rng(7)
    b, h, _ = shape
    c = random_case(rng, shape, per_position=False)
    mask = rng.uniform(0, 1, (b, h)).astype(np.float32)
    mask[:, : h // 3] = 0.0  # a frozen prefix
    strength = rng.uniform(0, 2, b).astype(np.float32)
    a = c["a"].copy()
    _rust.euler_step(a, c["v"], c["gamma"], c["beta"], dtau=-0.25, mask=mask, strength=strength)
    scale = (strength[:, None] * mask).astype(np.float32)
    expected = torch_step(c["a"], c["v"], c["gamma"], c["beta"], -0.25, scale)
    np.testing.assert_allclose(a, expected, rtol=0, atol=1e-6)


def test_masked_positions_are_plain_euler_exactly() -> None:
    rng = np.random.default_rng(1)
    c = random_case(rng, (2, 10, 7), per_position=True)
    mask = np.ones(10, np.float32)
    mask[:4] = 0.0
    steered, plain = c["a"].copy(), c["a"].copy()
    _rust.euler_step(steered, c["v"], c["gamma"], c["beta"], dtau=-0.1, mask=mask)
    _rust.euler_step(plain, c["v"], dtau=-0.1)
    np.testing.assert_array_equal(steered[:, :4], plain[:, :4])
    assert not np.array_equal(steered[:, 4:], plain[:, 4:])


@pytest.mark.parametrize("num_steps", [1, 10, 100])
def test_zero_modulation_is_plain_euler_exactly(num_steps: int) -> None:
    rng = np.random.default_rng(num_steps)
    noise = rng.standard_normal((3, 16, 7)).astype(np.float32)
    weights = rng.standard_normal((7, 7)).astype(np.float32) * 0.2
    zeros = np.zeros((3, 7), np.float32)

    def velocity(chunk: np.ndarray, tau: float) -> np.ndarray:
        return (np.tanh(chunk @ weights) + np.float32(tau)).astype(np.float32)

    steered = _rust.integrate(noise, num_steps, lambda x, t: (velocity(x, t), zeros, zeros))
    unsteered = _rust.integrate(noise, num_steps, velocity)
    plain = noise.copy()
    for k in range(num_steps):
        plain = plain + np.float32(-1.0 / num_steps) * velocity(plain, 1 - k / num_steps)
    np.testing.assert_array_equal(steered, unsteered)
    np.testing.assert_array_equal(steered, plain)


def test_loop_matches_torch_reference_with_step_weights() -> None:
    rng = np.random.default_rng(3)
    num_steps, shape = 10, (2, 50, 32)
    noise = rng.standard_normal(shape).astype(np.float32)
    w = rng.standard_normal((32, 32)).astype(np.float32) * 0.1
    gamma = (0.2 * rng.standard_normal((2, 32))).astype(np.float32)
    beta = (0.2 * rng.standard_normal((2, 50, 32))).astype(np.float32)
    step_weights = np.linspace(1.0, 0.2, num_steps).astype(np.float32)
    strength = np.array([0.5, 1.5], np.float32)
    mask = np.ones((2, 50), np.float32)
    mask[:, :5] = 0

    def field(x: np.ndarray, tau: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return (np.sin(x @ w) * np.float32(tau)).astype(np.float32), gamma, beta

    got = _rust.integrate(
        noise, num_steps, field, mask=mask, strength=strength, step_weights=step_weights
    )
    expected = noise.copy()
    for k in range(num_steps):
        scale = (strength[:, None] * step_weights[k] * mask).astype(np.float32)
        v, g, b = field(expected, 1 - k / num_steps)
        expected = torch_step(expected, v, g[:, None, :], b, -1.0 / num_steps, scale)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-5)


def test_straight_flow_lands_on_target() -> None:
    """For x_tau = tau*eps + (1-tau)*a the field (x - a)/tau is straight: Euler is exact."""
    rng = np.random.default_rng(5)
    target = rng.standard_normal((2, 16, 7)).astype(np.float32)
    noise = rng.standard_normal((2, 16, 7)).astype(np.float32)
    for n in (1, 10, 100):
        out = _rust.integrate(
            noise, n, lambda x, tau: ((x - target) / np.float32(tau)).astype(np.float32)
        )
        np.testing.assert_allclose(out, target, atol=2e-5)


def test_linear_decay_matches_discrete_and_continuous_solutions() -> None:
    """dx/dtau = lam*x from tau=1 to 0: Euler gives x*(1 - lam/N)^N, the ODE x*exp(-lam)."""
    lam, noise = 0.8, np.full((1, 4, 3), 2.0, np.float32)
    for n in (1, 10, 100):
        out = _rust.integrate(noise, n, lambda x, tau: (np.float32(lam) * x).astype(np.float32))
        np.testing.assert_allclose(out, 2.0 * (1 - lam / n) ** n, rtol=1e-5)
    out = _rust.integrate(noise, 2000, lambda x, tau: (np.float32(lam) * x).astype(np.float32))
    np.testing.assert_allclose(out, 2.0 * np.exp(-lam), rtol=1e-3)


def test_field_sees_fresh_flow_times() -> None:
    seen: list[float] = []

    def field(x: np.ndarray, tau: float) -> np.ndarray:
        seen.append(tau)
        return np.zeros_like(x)

    _rust.integrate(np.zeros((1, 2, 2), np.float32), 7, field)
    assert seen == [1 - k / 7 for k in range(7)] == _rust.flow_times(7)


def test_noise_is_not_modified() -> None:
    noise = np.ones((1, 3, 2), np.float32)
    out = _rust.integrate(noise, 4, lambda x, t: np.ones_like(x))
    np.testing.assert_array_equal(noise, 1.0)
    np.testing.assert_allclose(out, 0.0, atol=1e-7)


def test_non_finite_velocity_names_the_step() -> None:
    def field(x: np.ndarray, tau: float) -> np.ndarray:
        v = np.zeros_like(x)
        if tau < 0.5:
            v[0, 1, 1] = np.nan
        return v

    with pytest.raises(NonFiniteError, match=r"velocity.*flow step 6"):
        _rust.integrate(np.zeros((1, 3, 2), np.float32), 10, field)


@pytest.mark.parametrize("operand", ["gamma", "beta"])
def test_non_finite_modulation_is_typed_and_changes_nothing(operand: str) -> None:
    rng = np.random.default_rng(0)
    c = random_case(rng, (1, 5, 3), per_position=False)
    c[operand][0, 2] = np.inf
    a = c["a"].copy()
    with pytest.raises(NonFiniteError, match=operand):
        _rust.euler_step(a, c["v"], c["gamma"], c["beta"], dtau=-0.1)
    np.testing.assert_array_equal(a, c["a"])


def test_overflow_is_reported() -> None:
    a = np.full((1, 1, 1), 3e38, np.float32)
    with pytest.raises(NonFiniteError, match="chunk"):
        _rust.euler_step(a, np.full_like(a, 3e38), dtau=1.0)


@pytest.mark.parametrize(
    ("chunk", "velocity", "message"),
    [
        (np.zeros((1, 4, 3)), np.zeros((1, 4, 3), np.float32), "float32"),
        (np.zeros((1, 4, 3), np.float32), np.zeros((1, 4, 3), np.float16), "float32"),
        (np.zeros((4, 3), np.float32), np.zeros((4, 3), np.float32), r"\(B, H, D\)"),
        (np.zeros((1, 4, 3), np.float32), np.zeros((1, 3, 4), np.float32), "expected shape"),
        (
            np.zeros((1, 3, 4), np.float32).transpose(0, 2, 1),
            np.zeros((1, 4, 3), np.float32),
            "C-contiguous",
        ),
        (np.zeros((1, 4, 3), np.float32), [[0.0]], "numpy array"),
    ],
)
def test_layout_errors_are_typed(chunk: np.ndarray, velocity: object, message: str) -> None:
    with pytest.raises(ArrayLayoutError, match=message):
        _rust.euler_step(chunk, velocity, dtau=-0.1)  # type: ignore[arg-type]


def test_modulation_shape_and_options_are_checked() -> None:
    a = np.zeros((2, 4, 3), np.float32)
    v = np.zeros_like(a)
    with pytest.raises(ArrayLayoutError, match="gamma"):
        _rust.euler_step(a, v, np.zeros((2, 4), np.float32), dtau=-0.1)
    with pytest.raises(ArrayLayoutError, match="mask"):
        _rust.euler_step(a, v, np.zeros((2, 3), np.float32), dtau=-0.1, mask=np.ones(5, np.float32))
    with pytest.raises(ArrayLayoutError, match=r"\[0, 1\]"):
        _rust.euler_step(
            a, v, np.zeros((2, 3), np.float32), dtau=-0.1, mask=np.full(4, 2.0, np.float32)
        )
    with pytest.raises(ArrayLayoutError, match="strength"):
        _rust.euler_step(
            a, v, np.zeros((2, 3), np.float32), dtau=-0.1, strength=np.ones(3, np.float32)
        )
    with pytest.raises(ArrayLayoutError, match="num_steps"):
        _rust.integrate(a, 0, lambda x, t: x)
    with pytest.raises(ArrayLayoutError, match="step_weights"):
        _rust.integrate(a, 3, lambda x, t: x, step_weights=np.ones(2, np.float32))
    with pytest.raises(ArrayLayoutError, match="tuple"):
        _rust.integrate(a, 3, lambda x, t: (x, x))  # type: ignore[arg-type,return-value]


def test_aliasing_the_chunk_is_refused() -> None:
    a = np.zeros((1, 4, 3), np.float32)
    with pytest.raises(ArrayLayoutError, match="shares memory"):
        _rust.euler_step(a, a, dtau=-0.1)
    # The loop hands its chunk to the field; returning it as the velocity is refused too.
    with pytest.raises(ArrayLayoutError, match="shares memory"):
        _rust.integrate(a, 2, lambda x, t: x)


def test_field_errors_propagate_unchanged() -> None:
    def field(x: np.ndarray, tau: float) -> np.ndarray:
        raise KeyError("from the policy")

    with pytest.raises(KeyError, match="from the policy"):
        _rust.integrate(np.zeros((1, 2, 2), np.float32), 3, field)


def test_errors_share_one_base() -> None:
    for cls in (ArrayLayoutError, NonFiniteError):
        assert issubclass(cls, CueflowError)


def test_step_releases_the_gil() -> None:
    """A Python thread makes progress while one large step runs in Rust."""
    a = np.zeros((16, 1000, 1000), np.float32)
    v = np.ones_like(a)
    ticks: list[float] = []
    stop = threading.Event()

    def count() -> None:
        while not stop.is_set():
            ticks.append(time.perf_counter())

    thread = threading.Thread(target=count)
    thread.start()
    while not ticks:
        time.sleep(0.001)
    inside = 0
    for _ in range(5):  # a few tries: the OS may not schedule the thread during one call
        start = time.perf_counter()
        _rust.euler_step(a, v, dtau=-0.01)
        end = time.perf_counter()
        inside = sum(start < t < end for t in list(ticks))
        if inside:
            break
    stop.set()
    thread.join()
    assert inside > 0


def test_sample_chunk_wrapper() -> None:
    rng = np.random.default_rng(2)
    noise = rng.standard_normal((1, 16, 7)).astype(np.float32)
    before = noise.copy()
    out = sample_chunk(noise, 10, lambda x, t: np.zeros_like(x))
    np.testing.assert_array_equal(out, before)
    np.testing.assert_array_equal(noise, before)
    assert out is not noise
