"""Uninstall what the active environment holds beyond the given locks (and the project itself).

A venv made before a lock changed keeps packages the lock no longer lists; removing them makes
`scripts/setup.sh` leave the same environment on an old checkout as on a fresh one.
"""

import re
import subprocess
import sys
from importlib import metadata
from pathlib import Path

KEEP = {"cueflow-rt", "pip"}
PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==", re.MULTILINE)


def canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def locked_names(paths: list[str]) -> set[str]:
    return {canonical(m) for p in paths for m in PIN.findall(Path(p).read_text())}


def main() -> None:
    wanted = locked_names(sys.argv[1:]) | KEEP
    installed = {canonical(d.metadata["Name"]) for d in metadata.distributions()}
    extra = sorted(installed - wanted)
    if extra:
        print("removing packages the lock does not list:", " ".join(extra))
        subprocess.run([sys.executable, "-m", "pip", "uninstall", "-y", "-q", *extra], check=True)


if __name__ == "__main__":
    main()
