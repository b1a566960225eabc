"""The Unity package has a ``.meta`` file for every file and folder, as Unity needs.

A UPM package installed from a git URL is immutable: Unity cannot write ``.meta`` files
into it, and it ignores assets that have none. So every file and folder under
``clients/unity`` (but the package root itself) has a checked-in ``.meta`` with a unique
guid, and no ``.meta`` is left over from a deleted asset.

New assets: ``python tests/clients/test_unity_meta.py --write`` adds the missing
``.meta`` files (existing ones are kept). Their guid is the MD5 of the package name and
the asset's path, so the same path always gets the same guid.
"""

from __future__ import annotations

import hashlib
import re
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml

PACKAGE = Path(__file__).resolve().parents[2] / "clients" / "unity"
NAME = "com.lipstream.client"

#: The settings block Unity writes under every importer name.
TAIL = "  externalObjects: {}\n  userData: \n  assetBundleName: \n  assetBundleVariant: \n"
MONO = (
    "  externalObjects: {}\n  serializedVersion: 2\n  defaultReferences: []\n"
    "  executionOrder: 0\n  icon: {instanceID: 0}\n  userData: \n  assetBundleName: \n"
    "  assetBundleVariant: \n"
)


def hidden(rel: Path) -> bool:
    """Unity skips names starting with '.' or ending with '~' (and everything under them)."""
    return any(p.startswith(".") or p.endswith("~") for p in rel.parts)


def assets() -> list[Path]:
    """Every file and folder of the package that Unity imports, relative to its root."""
    out: list[Path] = []
    for p in sorted(PACKAGE.rglob("*")):
        rel = p.relative_to(PACKAGE)
        if not hidden(rel) and p.suffix != ".meta":
            out.append(rel)
    return out


def metas() -> list[Path]:
    rels = (p.relative_to(PACKAGE) for p in PACKAGE.rglob("*.meta"))
    return sorted(r for r in rels if not hidden(r))


def meta_of(rel: Path) -> Path:
    return rel.with_name(rel.name + ".meta")


def importer(rel: Path) -> str:
    """The importer Unity picks for an asset (folders: DefaultImporter with folderAsset)."""
    if (PACKAGE / rel).is_dir():
        return "DefaultImporter"
    if rel.as_posix() == "package.json":
        return "PackageManifestImporter"
    return {
        ".cs": "MonoImporter",
        ".asmdef": "AssemblyDefinitionImporter",
        ".md": "TextScriptImporter",
        ".txt": "TextScriptImporter",
        ".json": "TextScriptImporter",
    }.get(rel.suffix, "DefaultImporter")


def guid(rel: Path) -> str:
    return hashlib.md5(f"{NAME}/{rel.as_posix()}".encode()).hexdigest()


def meta_text(rel: Path) -> str:
    """The .meta Unity would write for ``rel``, with the path-derived guid."""
    head = f"fileFormatVersion: 2\nguid: {guid(rel)}\n"
    if (PACKAGE / rel).is_dir():
        head += "folderAsset: yes\n"
    kind = importer(rel)
    return f"{head}{kind}:\n{MONO if kind == 'MonoImporter' else TAIL}"


def load(rel: Path) -> dict[str, Any]:
    data = yaml.safe_load((PACKAGE / rel).read_text())
    assert isinstance(data, dict), rel
    return data


def test_the_package_is_where_the_test_looks() -> None:
    assert (PACKAGE / "package.json").is_file()
    assert any(r.suffix == ".cs" for r in assets())
    assert any((PACKAGE / r).is_dir() for r in assets())


def test_every_file_and_folder_has_a_meta() -> None:
    missing = [r.as_posix() for r in assets() if not (PACKAGE / meta_of(r)).is_file()]
    assert not missing, f"no .meta for {missing}: python tests/clients/test_unity_meta.py --write"


def test_every_meta_has_its_asset() -> None:
    orphans = [m.as_posix() for m in metas() if not (PACKAGE / m.with_suffix("")).exists()]
    assert not orphans, f".meta without an asset (delete it): {orphans}"


def test_metas_are_yaml_with_unique_guids() -> None:
    seen: dict[str, str] = {}
    for m in metas():
        data = load(m)
        assert data.get("fileFormatVersion") == 2, m
        g = data.get("guid")
        assert isinstance(g, str) and re.fullmatch(r"[0-9a-f]{32}", g), (m, g)
        assert g not in seen, f"{m} has the guid of {seen[g]}"
        seen[g] = m.as_posix()
    assert len(seen) == len(assets())


@pytest.mark.parametrize("rel", assets(), ids=lambda r: r.as_posix())
def test_meta_has_the_importer_unity_uses(rel: Path) -> None:
    data = load(meta_of(rel))
    kind = importer(rel)
    assert kind in data, (rel, sorted(data))
    assert isinstance(data[kind], dict)
    assert (data.get("folderAsset") is True) == (PACKAGE / rel).is_dir(), rel


def write_missing() -> list[Path]:
    written = []
    for rel in assets():
        path = PACKAGE / meta_of(rel)
        if not path.exists():
            path.write_text(meta_text(rel))
            written.append(path)
    return written


if __name__ == "__main__":  # pragma: no cover
    if sys.argv[1:] == ["--write"]:
        for p in write_missing():
            print(p)
        sys.exit(0)
    sys.exit(pytest.main([__file__, "-v"]))
