"""Write or check the dependency lock, ``requirements-lock.txt``.

The lock is a pip constraints file with the exact version of every package that
``pip install -e ".[dev,sweeps,ray]"`` installs (the extras in ``LOCKED_EXTRAS``; torch's CPU
build included), plus pip and setuptools.
Its header records a digest of the dependency lists in ``pyproject.toml``, so that a change
there without a new lock is caught.

    python scripts/lock.py write VENV_PYTHON   # print a lock of what that environment holds
    python scripts/lock.py check               # the lock matches pyproject.toml (exit 1 if not)

``make lock`` builds a fresh environment, writes the lock from it and runs the tests.
"""

from __future__ import annotations

import hashlib
import json
import re
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LOCK = ROOT / "requirements-lock.txt"
PYPROJECT = ROOT / "pyproject.toml"
#: The extras that the lock covers (what ``make install`` installs).
LOCKED_EXTRAS = ("dev", "sweeps", "ray")
#: Installer packages kept in the lock (``pip freeze`` leaves them out by default).
TOOLS = ("pip", "setuptools")
DIGEST_PREFIX = "# pyproject digest: "


def _canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _requirements() -> list[str]:
    project = tomllib.loads(PYPROJECT.read_text())["project"]
    reqs = list(project["dependencies"])
    for extra in LOCKED_EXTRAS:
        reqs += project.get("optional-dependencies", {}).get(extra, [])
    return reqs


def pyproject_digest() -> str:
    """A digest of the locked dependency lists and the build requirements."""
    data = tomllib.loads(PYPROJECT.read_text())
    payload = {
        "requires-python": data["project"].get("requires-python"),
        "requirements": _requirements(),
        "build": data.get("build-system", {}).get("requires", []),
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def write(python: str) -> str:
    """The lock text for the environment of ``python``."""
    frozen = subprocess.run(
        [python, "-m", "pip", "freeze", "--all", "--exclude-editable"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.splitlines()
    version = subprocess.run(
        [python, "-c", "import sys; print('%d.%d' % sys.version_info[:2])"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    pins = []
    for line in frozen:
        if not line or line.startswith("#") or "==" not in line:
            continue
        name, ver = line.split("==", 1)
        if _canonical(name) in ("wheel", "ptsl-torchrl"):
            continue
        # A local label (torch's "+cpu") is left out: "==2.13.0" matches every build of 2.13.0,
        # so a CUDA machine takes the CUDA build of the same release.
        pins.append(f"{_canonical(name)}=={ver.split('+', 1)[0]}")
    header = [
        "# The locked dependency set of ptsl_torchrl (a pip constraints file).",
        f"# Written by `make lock` (scripts/lock.py) on CPython {version}; do not edit by hand.",
        f"{DIGEST_PREFIX}{pyproject_digest()}",
    ]
    return "\n".join([*header, *sorted(pins)]) + "\n"


def read_lock() -> tuple[str | None, dict[str, str]]:
    digest, pins = None, {}
    for line in LOCK.read_text().splitlines():
        if line.startswith(DIGEST_PREFIX):
            digest = line[len(DIGEST_PREFIX) :].strip()
        elif line and not line.startswith("#"):
            name, ver = line.split("==", 1)
            pins[_canonical(name)] = ver.strip()
    return digest, pins


def check() -> list[str]:
    """What is wrong with the lock (an empty list when it matches ``pyproject.toml``)."""
    from packaging.requirements import Requirement

    if not LOCK.is_file():
        return [f"{LOCK.name} is missing: run `make lock`"]
    digest, pins = read_lock()
    problems = []
    if digest != pyproject_digest():
        problems.append(
            f"{LOCK.name} was written for other dependency lists than pyproject.toml's "
            "(its digest differs): run `make lock`"
        )
    for text in _requirements():
        req = Requirement(text)
        if req.marker is not None and not req.marker.evaluate():
            continue
        name = _canonical(req.name)
        if name not in pins:
            problems.append(f"{req.name} is required by pyproject.toml but not in {LOCK.name}")
        elif not req.specifier.contains(pins[name], prereleases=True):
            problems.append(f"{LOCK.name} pins {name}=={pins[name]}, outside {text!r}")
    for tool in TOOLS:
        if tool not in pins:
            problems.append(f"{LOCK.name} does not pin {tool}")
    return problems


def main(argv: list[str]) -> int:
    if len(argv) == 2 and argv[0] == "write":
        sys.stdout.write(write(argv[1]))
        return 0
    if argv == ["check"]:
        problems = check()
        for problem in problems:
            print(f"error: {problem}", file=sys.stderr)
        if not problems:
            print(f"{LOCK.name} matches pyproject.toml")
        return 1 if problems else 0
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
