"""``cueflow smoke``: drive the three Rust pieces from Python and print what they did.

No hardware, no network, no torch: a steered 10-step flow on a toy field, a chunk queue fed
late chunks at the 15 Hz action rate, and a PiPER joint command encoded to CAN frames, decoded
back, and answered by feedback frames that the arm-state aggregator assembles. Every figure it
prints is computed in this run; it exits non-zero if a check fails.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

import numpy as np

from cueflow_rt import FrameDecodeError, _rust
from cueflow_rt.integrate import sample_chunk

HORIZON, ACTION_DIM, NUM_STEPS = 16, 7, 10


def smoke_integrator(rng: np.random.Generator) -> bool:
    """The straight flow from noise to a target chunk (the flow-matching target velocity
    ``noise - target`` is constant along it, so Euler is exact), then the same flow steered."""
    target = rng.uniform(-1, 1, (1, HORIZON, ACTION_DIM)).astype(np.float32)
    noise = rng.standard_normal((1, HORIZON, ACTION_DIM)).astype(np.float32)
    taus: list[float] = []

    velocity = noise - target

    def straight(chunk: np.ndarray, tau: float) -> np.ndarray:
        taus.append(tau)
        return velocity

    plain = sample_chunk(noise, NUM_STEPS, straight)
    # beta adds a velocity of -0.05 on the gripper every step: dtau = -1/N over N steps moves
    # the result by +0.05 there, and nowhere else.
    gamma = np.zeros((1, ACTION_DIM), np.float32)
    beta = np.zeros((1, ACTION_DIM), np.float32)
    beta[0, -1] = -0.05
    steered = sample_chunk(noise, NUM_STEPS, lambda c, t: (straight(c, t), gamma, beta))
    shift = (steered - plain)[0]
    print("integrator: 10 steered Euler steps on (1, 16, 7), noise at tau = 1")
    print(f"  flow times seen by the field: {[round(t, 2) for t in taus[:NUM_STEPS]]}")
    print(f"  plain flow lands on the target: max |error| = {np.abs(plain - target).max():.2e}")
    print(f"  steering moved the gripper column by {shift[:, -1].mean():+.4f} (expected +0.05),")
    print(f"  the other columns by at most {np.abs(shift[:, :-1]).max():.2e}")
    return bool(np.abs(plain - target).max() < 1e-5 and abs(shift[:, -1].mean() - 0.05) < 1e-4)


def smoke_queue() -> bool:
    """Chunks computed from observations two steps old, consumed at the action rate."""
    queue = _rust.ChunkQueue(np.zeros(ACTION_DIM, np.float32))
    executed: list[int] = []
    for k in range(40):
        if k % 8 == 2:  # an observation taken at step k - 2 comes back now, two steps late
            k_obs = k - 2
            steps = np.arange(k_obs, k_obs + HORIZON, dtype=np.float32)
            chunk = np.repeat(steps[:, None], ACTION_DIM, axis=1)  # action i encodes its step
            result = queue.push(chunk, k_obs)
            if k == 2:
                print(
                    f"  first push: {result.status}, delay {result.delay_steps} steps, "
                    f"{result.stale_dropped} stale actions dropped"
                )
        popped = queue.pop()
        if popped.status == "executed":
            executed.append(int(popped.action[0]))
            assert int(popped.action[0]) == popped.step, "an action ran at the wrong step"
    stats = queue.stats()
    print("queue: 40 steps at 15 Hz, a 16-step chunk every 8 steps, each 2 steps late")
    print(
        f"  executed steps {executed[0]}..{executed[-1]}, each once, in order: "
        f"{executed == list(range(executed[0], executed[-1] + 1))}"
    )
    print(
        f"  stale steps dropped {stats.stale_steps_dropped}, underruns {stats.underruns}, "
        f"idle steps before the first chunk {stats.idle_steps}, recent delays {queue.recent_delays()}"
    )
    leftover = queue.leftover(pad_to=HORIZON)
    print(
        f"  leftover for real-time chunking: {leftover.real_steps} real steps from step "
        f"{leftover.start_step}, padded to {leftover.actions.shape[0]}"
    )
    return executed == list(range(executed[0], executed[-1] + 1)) and stats.underruns == 0


def smoke_codec() -> bool:
    """A joint command set to frames and back; feedback frames into the aggregator."""
    q = [0.2, 0.5, -0.6, 0.3, -0.4, 0.5]
    frames = _rust.encode_joint_command(q, gripper_m=0.03, speed_percent=50)
    print("codec: joint command set for q = [0.2, 0.5, -0.6, 0.3, -0.4, 0.5] rad, gripper 30 mm")
    for can_id, data in frames:
        decoded = _rust.decode_frame(can_id, data)
        kind = decoded.kind if isinstance(decoded, _rust.Frame) else "not ours"
        print(f"  0x{can_id:03X}  {data.hex(' ').upper()}  {kind}")
    round_trip = [
        v
        for can_id, data in frames
        if 0x155 <= can_id <= 0x157
        for v in _decoded_angles(can_id, data)
    ]
    worst = max(abs(a - b) for a, b in zip(round_trip, q, strict=True))
    print(
        f"  decoded back: worst angle error {math.degrees(worst) * 1000:.3f} mdeg "
        "(rounding to 0.001 deg)"
    )

    aggregator = _rust.ArmStateAggregator()
    t0 = 100.0
    for i, (can_id, pair) in enumerate(
        zip((0x2A5, 0x2A6, 0x2A7), (q[0:2], q[2:4], q[4:6]), strict=True)
    ):
        aggregator.feed(can_id, _rust.encode_frame(can_id, {"q_rad": tuple(pair)}), t0 + 0.001 * i)
    outcome = aggregator.feed(0x481, bytes(8), t0)  # periodic end-velocity feedback: not ours
    try:
        aggregator.feed(0x2A5, bytes(7), t0)  # a malformed frame of a known ID
        malformed = "accepted (wrong!)"
    except FrameDecodeError as error:
        malformed = f"FrameDecodeError: {error}"
    state = aggregator.state(t0 + 0.010)
    joints = state.joints_rad or []
    print(
        f"  aggregator: joints {[round(j, 4) for j in joints]}, age {state.joints_age_s * 1000:.1f} ms"
        if state.joints_age_s is not None
        else "  aggregator: no joints"
    )
    print(f"  0x481 -> {outcome}; 7-byte 0x2A5 -> {malformed}")
    print(f"  counters {aggregator.counters}")
    return worst < math.radians(0.001) and outcome == "not_ours" and "FrameDecodeError" in malformed


def _decoded_angles(can_id: int, data: bytes) -> tuple[float, ...]:
    frame = _rust.decode_frame(can_id, data)
    assert isinstance(frame, _rust.Frame)
    angles = frame["q_rad"]
    assert isinstance(angles, tuple)
    return tuple(float(a) for a in angles)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cueflow smoke", description=__doc__)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    results: dict[str, bool] = {}
    checks: tuple[tuple[str, Callable[[], bool]], ...] = (
        ("integrator", lambda: smoke_integrator(rng)),
        ("queue", smoke_queue),
        ("codec", smoke_codec),
    )
    for name, run in checks:
        results[name] = run()
        print()
    print("smoke: " + ", ".join(f"{k} {'ok' if v else 'FAILED'}" for k, v in results.items()))
    return 0 if all(results.values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
