"""Write the requirements of one image role, taken from pyproject.toml and checked against the lock.

Used inside the Docker builds (stdlib only, Python >= 3.11 for tomllib):

    python docker/requirements.py --extras service,viz --packages websockets,msgpack > /tmp/req.txt
    pip install -c requirements.lock -r /tmp/req.txt

It prints the project's core dependencies, the dependencies of the named extras and the named
extra packages, one per line. The dependency layer of an image is installed from this list before
the source is copied in, so editing code does not reinstall torch. Every printed requirement must
be pinned in requirements.lock; otherwise this exits with status 1 and names the unpinned ones,
so an image never installs a version the lock does not fix.
"""

from __future__ import annotations

import argparse
import re
import sys
import tomllib
from pathlib import Path

_NAME = re.compile(r"^\s*([A-Za-z0-9][A-Za-z0-9._-]*)")


def normalize(name: str) -> str:
    """PEP 503 normalised project name."""
    return re.sub(r"[-_.]+", "-", name).lower()


def requirement_name(requirement: str) -> str:
    """The normalised project name of a PEP 508 requirement string."""
    match = _NAME.match(requirement)
    if not match:
        raise ValueError(f"cannot read a project name from requirement {requirement!r}")
    return normalize(match.group(1))


def lock_pins(lock_text: str) -> dict[str, str]:
    """{normalised name: version} of every ``name==version`` line of a lock file."""
    pins: dict[str, str] = {}
    for raw in lock_text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        name, sep, version = line.partition("==")
        if not sep or not version.strip():
            raise ValueError(f"lock line is not 'name==version': {raw!r}")
        pins[normalize(name.strip())] = version.strip()
    return pins


def role_requirements(pyproject: dict, extras: list[str], packages: list[str]) -> list[str]:
    """Core dependencies + the extras' dependencies + extra packages, without duplicates."""
    project = pyproject["project"]
    optional = project.get("optional-dependencies", {})
    out: list[str] = list(project.get("dependencies", []))
    for extra in extras:
        if extra not in optional:
            raise ValueError(f"pyproject.toml has no extra {extra!r} (have: {sorted(optional)})")
        out.extend(optional[extra])
    out.extend(packages)
    seen: set[str] = set()
    unique: list[str] = []
    for req in out:
        if req not in seen:
            seen.add(req)
            unique.append(req)
    return unique


def _split(value: str) -> list[str]:
    return [item.strip() for item in value.split(",") if item.strip()]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--extras", default="", help="comma-separated extras of pyproject.toml")
    parser.add_argument("--packages", default="", help="comma-separated extra package names")
    parser.add_argument("--pyproject", default="pyproject.toml")
    parser.add_argument("--lock", default="requirements.lock")
    args = parser.parse_args(argv)

    pyproject = tomllib.loads(Path(args.pyproject).read_text(encoding="utf-8"))
    pins = lock_pins(Path(args.lock).read_text(encoding="utf-8"))
    try:
        reqs = role_requirements(pyproject, _split(args.extras), _split(args.packages))
        unpinned = sorted({requirement_name(r) for r in reqs} - set(pins))
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    if unpinned:
        print(f"error: not pinned in {args.lock}: {', '.join(unpinned)} (run ./dev lock)", file=sys.stderr)
        return 1
    sys.stdout.write("".join(f"{r}\n" for r in reqs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
