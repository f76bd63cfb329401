"""One error root: every exception class the package defines, the Rust extension's included,
derives from ``CueflowError``, so ``except CueflowError`` catches any error the library raises.
The standard base a caller may rely on (``ValueError``, ``ConnectionError``, ...) stays beside it.

Private classes (a leading underscore) are left out: they are control-flow signals caught inside
their own module (``policy.lerobot_flow._PrefixReady`` stops a forward pass early), never errors
a caller sees.
"""

from __future__ import annotations

import importlib
import pkgutil

import pytest

import cueflow_rt
from cueflow_rt._rust import CueflowError
from cueflow_rt.bridge.errors import DeployError
from cueflow_rt.config import ProfileError
from cueflow_rt.demo.cli import MissingCheckpointError
from cueflow_rt.runtime.action_check import ActionSpecMismatchError
from cueflow_rt.runtime.client import LinkError, ServerError
from cueflow_rt.runtime.spec import ObservationError


def package_exceptions() -> dict[str, type[BaseException]]:
    """Every public exception class defined in a module of the package, by its full name."""
    found: dict[str, type[BaseException]] = {}
    names = [m.name for m in pkgutil.walk_packages(cueflow_rt.__path__, "cueflow_rt.")]
    for name in names:
        if name.endswith(".__main__"):  # `python -m` entry points run their command on import
            continue
        module = importlib.import_module(name)
        for obj in vars(module).values():
            defined_here = isinstance(obj, type) and obj.__module__ == name
            if defined_here and issubclass(obj, BaseException) and not obj.__name__.startswith("_"):
                found[f"{name}.{obj.__qualname__}"] = obj
    return found


EXCEPTIONS = package_exceptions()


def test_the_walk_finds_the_package_errors() -> None:
    # Both halves: the Rust extension's errors and the Python modules' own.
    assert "cueflow_rt._rust.FrameDecodeError" in EXCEPTIONS
    assert "cueflow_rt.arm.errors.SafetyStopError" in EXCEPTIONS
    assert "cueflow_rt.config._reader.ProfileError" in EXCEPTIONS
    assert len(EXCEPTIONS) > 40


@pytest.mark.parametrize("name", sorted(EXCEPTIONS))
def test_every_package_error_derives_from_the_root(name: str) -> None:
    assert issubclass(EXCEPTIONS[name], CueflowError), f"{name} does not derive from CueflowError"


@pytest.mark.parametrize(
    ("error", "standard"),
    [
        (ProfileError, ValueError),
        (ObservationError, ValueError),
        (ActionSpecMismatchError, ValueError),
        (ServerError, RuntimeError),
        (LinkError, ConnectionError),
        (DeployError, RuntimeError),
        (MissingCheckpointError, FileNotFoundError),
    ],
)
def test_the_standard_base_stays(error: type[BaseException], standard: type[BaseException]) -> None:
    assert issubclass(error, standard)
