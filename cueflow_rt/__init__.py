"""cueflow_rt: steer a frozen flow-matching VLA with a spatial cue and drive an AgileX PiPER arm."""

from cueflow_rt._rust import (
    ArrayLayoutError,
    CueflowError,
    FrameDecodeError,
    NonFiniteError,
    QueueMisuseError,
    ValueRangeError,
)

__all__ = [
    "ArrayLayoutError",
    "CueflowError",
    "FrameDecodeError",
    "NonFiniteError",
    "QueueMisuseError",
    "ValueRangeError",
]
