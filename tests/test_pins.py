"""constraints.txt, the versions ``.ci/install`` installs, against pyproject.toml and this
environment: every requirement pinned to one version its range allows, and the versions
this suite runs with are those pins, so a green suite here is a green suite on a fresh
machine (``.ci/run`` checks that one: a new virtualenv, the README's test command).

The pins are refreshed with ``bash .ci/lock`` (README, "Pinned versions")."""

from __future__ import annotations

import importlib.metadata
import tomllib
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]
CONSTRAINTS = ROOT / "constraints.txt"
REFRESH = "refresh them with `bash .ci/lock` (README, Pinned versions)"


def pins() -> dict[str, Version]:
    """constraints.txt as {canonical name: pinned version}; every line ``name==version``."""
    out: dict[str, Version] = {}
    for n, raw in enumerate(CONSTRAINTS.read_text().splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        name, sep, version = line.partition("==")
        assert sep and name and version, f"constraints.txt:{n}: {raw!r} is not name==version"
        key = canonicalize_name(name)
        assert key not in out, f"constraints.txt:{n}: {name} pinned twice"
        out[key] = Version(version)
    return out


def requirements() -> list[tuple[str, Requirement]]:
    """Every requirement of pyproject.toml: (where it is, the requirement)."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    out = [("dependencies", Requirement(r)) for r in project["dependencies"]]
    for extra in ("test", "bench"):  # what .ci/install installs
        out += [(f"[{extra}]", Requirement(r)) for r in project["optional-dependencies"][extra]]
    return out


def test_every_requirement_is_pinned_within_its_range() -> None:
    pinned = pins()
    bad = []
    for where, req in requirements():
        if req.marker is not None and not req.marker.evaluate():
            continue
        version = pinned.get(canonicalize_name(req.name))
        if version is None:
            bad.append(f"{req.name} ({where}) has no pin")
        elif not req.specifier.contains(version, prereleases=True):
            bad.append(f"{req.name}=={version} is outside {where}'s {req}")
    assert not bad, f"constraints.txt vs pyproject.toml ({REFRESH}):\n" + "\n".join(bad)


def test_this_environment_has_the_pinned_versions() -> None:
    """The tools that judge the code (mypy, ruff, pytest and its plugins, hypothesis) and
    the libraries whose stubs mypy reads give other verdicts at other versions: a run with
    others is not the run CI does. ``bash .ci/install`` installs the pins."""
    wrong = []
    for name, version in sorted(pins().items()):
        try:
            have = Version(importlib.metadata.version(name))
        except importlib.metadata.PackageNotFoundError:
            wrong.append(f"{name}: not installed, pinned {version}")
            continue
        if have != version:
            wrong.append(f"{name}: {have} installed, pinned {version}")
    assert not wrong, (
        "this environment is not the pinned one (`bash .ci/install` installs the pins"
        ", `bash .ci/run` tests in a fresh virtualenv):\n" + "\n".join(wrong)
    )
