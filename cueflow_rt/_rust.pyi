"""Type stubs for the compiled module ``cueflow_rt._rust`` (hand-written; checked by mypy.stubtest)."""

from collections.abc import Callable

import numpy as np
import numpy.typing as npt

__version__: str

# ---- errors -------------------------------------------------------------------------------------

class CueflowError(Exception): ...
class ArrayLayoutError(CueflowError): ...
class NonFiniteError(CueflowError): ...
class ValueRangeError(CueflowError): ...
class FrameDecodeError(CueflowError): ...
class QueueMisuseError(CueflowError): ...

# ---- integrate ----------------------------------------------------------------------------------

# ---- queue --------------------------------------------------------------------------------------

# ---- piper --------------------------------------------------------------------------------------
