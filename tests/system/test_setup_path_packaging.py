"""Issue 13 item 10: the install prints no setuptools warnings. Static checks of pyproject.toml
for the two warnings seen (a real build needs setuptools >= 77 from the network; `pip wheel -v
--no-deps .` shows no BuildBackendWarning since this change)."""

from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_license_is_an_spdx_string_with_a_setuptools_that_reads_it():
    assert PROJECT["project"]["license"] == "MIT"  # a table is deprecated (BuildBackendWarning)
    requires = PROJECT["build-system"]["requires"]
    assert any(
        r.replace(" ", "").startswith("setuptools>=") and int(r.split(">=")[1].split(".")[0]) >= 77 for r in requires
    ), requires


def test_every_folder_shipped_as_package_data_is_a_listed_package():
    """setuptools warns "Package 'firmware_link.c' is absent from the packages configuration" for
    a folder inside a package whose files are shipped but which is not listed itself."""
    tool = PROJECT["tool"]["setuptools"]
    packages = set(tool["packages"])
    for package, patterns in tool["package-data"].items():
        assert package in packages, package
        for pattern in patterns:
            assert "/" not in pattern, (
                f"{package}: {pattern!r} reaches into a sub-folder: list that folder as a package"
            )
    for package in packages:
        folder = ROOT / package.replace(".", "/")
        assert folder.is_dir(), package
        for sub in folder.iterdir():
            if sub.is_dir() and sub.name not in ("__pycache__", "build", "examples") and any(sub.glob("*.[ch]")):
                assert f"{package}.{sub.name}" in packages, f"{package}.{sub.name} holds sources but is not listed"
    shipped = [
        p.name for p in (ROOT / "firmware_link" / "c").iterdir() if p.suffix in (".c", ".h") or p.name == "Makefile"
    ]
    assert shipped and set(tool["package-data"]["firmware_link.c"]) == {"*.c", "*.h", "Makefile"}
