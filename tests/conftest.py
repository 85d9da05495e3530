"""Factory fixtures: datasets are built by the real writer from generated episodes, never shipped."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("DUSTDATA_QUIET", "1")

# Real logs from other projects' recorders, kept in the repo (tests/data/README.md says whose).
REALDATA = Path(os.environ.get("DUST_REALDATA", Path(__file__).resolve().parent / "data" / "realdata"))


def pytest_sessionstart(session):
    if not REALDATA.is_dir():
        raise pytest.UsageError(f"{REALDATA}: real-data logs not found; the tests read the ones in "
                                f"tests/data/realdata (or the folder DUST_REALDATA names)")


@pytest.fixture
def make_dataset(tmp_path):
    """make_dataset(name="ds", episodes=3, frames=20, embodiment=..., **writer kwargs) -> Path."""
    from dustdata.convert import run, synthetic
    from dustdata.embodiment import Embodiment
    from dustdata.shards.writer import DatasetWriter

    def make(name: str = "ds", episodes: int = 3, frames: int = 20, embodiment: str = "franka_fr3_joint",
             size=(48, 64), seed: int = 0, **writer_kwargs) -> Path:
        emb = Embodiment.resolve(embodiment)
        out = tmp_path / name
        settings = {"converter": "synthetic", "episodes": episodes, "frames": frames, "seed": seed}
        with DatasetWriter(out, settings=settings, **writer_kwargs) as w:
            run(synthetic.sources(episodes, seed), synthetic.reader(emb, frames, size), w)
        return out

    return make


def read_members(shard: Path) -> list[tuple[str, bytes]]:
    import tarfile

    with tarfile.open(shard) as tar:
        return [(m.name, tar.extractfile(m).read()) for m in tar]


def rewrite_shard(root: Path, index: int, transform, update_manifest: bool = True) -> Path:
    """Rewrite shard `index` of dataset `root` with `transform(members) -> members`.

    With update_manifest, the manifest's sha256/bytes follow, so the only fault left is the one
    the transform put in (corrupting a file on purpose is what these tests are for).
    """
    import json

    from dustdata.shards.files import sha256_file
    from dustdata.shards.writer import write_tar_member
    import tarfile

    manifest = json.loads((root / "manifest.json").read_text())
    shard = root / manifest["shards"][index]["path"]
    members = transform(read_members(shard))
    with tarfile.open(shard, "w", format=tarfile.PAX_FORMAT) as tar:
        for name, data in members:
            write_tar_member(tar, name, data)
    if update_manifest:
        entry = manifest["shards"][index]
        entry["sha256"], entry["bytes"] = sha256_file(shard), shard.stat().st_size
        manifest["totals"]["bytes"] = sum(s["bytes"] for s in manifest["shards"])
        (root / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    return shard


@pytest.fixture
def shardtools():
    class T:
        read = staticmethod(read_members)
        rewrite = staticmethod(rewrite_shard)
    return T


def files_of(root: Path) -> dict[str, bytes]:
    """Every file of a dataset folder, by relative path: for byte-identity checks."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def kill_midway(args: list[str], out: Path, shards: int = 2, timeout_s: float = 120,
                journal: str = ".dustdata-progress.json") -> None:
    """Run `args + ["-o", out]` and SIGKILL it once its journal (`out/journal`) lists `shards` complete shards."""
    import json
    import signal
    import subprocess
    import time

    proc = subprocess.Popen(args + ["-o", str(out)], env=dict(os.environ, DUSTDATA_QUIET="1"))
    deadline = time.time() + timeout_s
    while time.time() < deadline and proc.poll() is None:
        path = out / journal
        if path.is_file() and len(json.loads(path.read_text())["shards"]) >= shards:
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.005)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the conversion finished before it could be killed"
