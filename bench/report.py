"""Shared by the benchmarks: what their JSON records about where they ran, and the floors' plain tar."""
from __future__ import annotations

import io
import platform
import tarfile
import subprocess
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from pipelines.machine import cpu_model  # noqa: F401  (the benchmarks import it from here)


def versions(*packages: str) -> dict:
    out = {"python": platform.python_version()}
    for pkg in packages:
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = None
    return out


def code_version() -> dict:
    """The commit benchmarked, and whether the measured library files differ from it."""
    def git(*a):
        try:
            return subprocess.run(["git", *a], cwd=Path(__file__).parent, capture_output=True, text=True,
                                  check=True).stdout.strip()
        except (OSError, subprocess.CalledProcessError):
            return None
    return {"commit": git("rev-parse", "HEAD"), "dustdata_changes": git("status", "--porcelain", "--", "../dustdata")}


def write_plain_tar(path, members) -> None:
    """The floors' writer: one plain tarfile tar of (name, bytes), no hashing, fsync or manifest."""
    with tarfile.open(path, "w", format=tarfile.PAX_FORMAT) as tar:
        for name, data in members:
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
