"""The `cueflow` command: the main job runs clean, subcommands resolve, help works."""

from __future__ import annotations

import subprocess
import sys

import pytest

from cueflow_rt import cli


def test_smoke_main_job_passes(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["smoke"]) == 0
    out = capsys.readouterr().out
    assert "smoke: integrator ok, queue ok, codec ok" in out


def test_every_registered_benchmark_module_exists() -> None:
    import importlib

    for module, _ in cli.BENCHMARKS.values():
        assert callable(importlib.import_module(module).main)


def test_every_registered_command_resolves() -> None:
    entries = list(cli.COMMANDS.values()) + [e for g in cli.GROUPS.values() for e in g.values()]
    for module, function, _ in entries:
        assert callable(cli._load(module, function))


def test_two_word_commands_dispatch(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["train", "base", "--help"])
    assert exit_info.value.code == 0
    assert "usage" in capsys.readouterr().out


def test_smoke_does_not_import_torch() -> None:
    """The main job before the demo is the robot side's: it must start without torch."""
    code = (
        "import sys; from cueflow_rt import cli; cli.main(['smoke']); print('torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == "False"


def test_unknown_command_is_a_usage_error() -> None:
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["no-such-command"])
    assert exit_info.value.code == 2


def test_benchmark_help_reaches_the_benchmark(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        cli.main(["bench", "integrate", "--help"])
    assert "--number" in capsys.readouterr().out  # the integrate benchmark's own option
    assert cli.main(["bench", "--help"]) == 0
    assert "integrate" in capsys.readouterr().out
