"""Each bad input: one clear line naming shard/key/member, and a non-zero exit."""
import io
import json

import numpy as np
import pytest

from dustdata.cli import main
from dustdata.samples import encode_json, encode_npy
from dustdata.validate import validate

KEY = "synthetic_000_00000_000003"


def cli(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out + out.err


@pytest.fixture
def ds(make_dataset):
    return make_dataset(episodes=2, frames=8, max_shard_samples=8)


def test_a_good_dataset_is_valid(ds, capsys):
    assert validate(ds) == []
    assert validate(ds, workers=2) == []
    assert cli(capsys, "validate", str(ds)) == (0, f"{ds}: valid\n")


def test_truncated_shard(ds, capsys):
    shard = ds / "shards" / "shard-000000.tar"
    shard.write_bytes(shard.read_bytes()[:-3000])
    code, out = cli(capsys, "validate", str(ds))
    assert code == 1
    assert "shards/shard-000000.tar: file: " in out and "(truncated or altered)" in out


def test_flipped_byte(ds, capsys):
    shard = ds / "shards" / "shard-000001.tar"
    data = bytearray(shard.read_bytes())
    data[2000] ^= 0x01
    shard.write_bytes(bytes(data))
    code, out = cli(capsys, "validate", str(ds))
    assert code == 1 and "shards/shard-000001.tar: file: sha256 differs from the manifest's" in out


def test_missing_member(ds, shardtools, capsys):
    shardtools.rewrite(ds, 0, lambda ms: [m for m in ms if m[0] != f"{KEY}.wrist.jpg"])
    code, out = cli(capsys, "validate", str(ds))
    assert code == 1 and f"shards/shard-000000.tar: key {KEY}: member wrist.jpg missing" in out


def test_duplicate_key(ds, shardtools, capsys):
    shardtools.rewrite(ds, 0, lambda ms: ms + [m for m in ms if m[0].startswith(KEY + ".")])
    code, out = cli(capsys, "validate", str(ds))
    assert code == 1 and f"key {KEY}: duplicate key" in out


def edit_member(shardtools, ds, member, edit):
    """Rewrite member `member` of sample KEY in shard 0 with `edit(bytes) -> bytes`."""
    name = f"{KEY}.{member}"
    shardtools.rewrite(ds, 0, lambda ms: [(n, edit(d) if n == name else d) for n, d in ms])


def edit_meta(**changes):
    def edit(data):
        meta = json.loads(data)
        for field, change in changes.items():
            meta[field] = change(meta[field])
        return encode_json(meta)
    return edit


def test_meta_json_violating_the_schema(ds, shardtools, capsys):
    edit_member(shardtools, ds, "meta.json", edit_meta(t=lambda _: "three"))
    code, out = cli(capsys, "validate", str(ds))
    assert code == 1 and f"key {KEY}: member meta.json: meta schema violated at t: 'three' is not of type 'integer'" in out


def test_nan_in_state(ds, shardtools, capsys):
    def nan_at_5(data):
        a = np.load(io.BytesIO(data))
        a[5] = np.nan
        return encode_npy(a)

    edit_member(shardtools, ds, "state.npy", nan_at_5)
    code, out = cli(capsys, "validate", str(ds))
    assert code == 1 and f"key {KEY}: member state.npy: non-finite value nan at index [5]" in out


def test_decreasing_timestamps(ds, shardtools, capsys):
    edit_member(shardtools, ds, "meta.json", edit_meta(timestamp_ns=lambda ts: ts - 10**9))
    code, out = cli(capsys, "validate", str(ds))
    assert code == 1 and f"key {KEY}: member meta.json: timestamp_ns" in out and "does not increase" in out


def test_manifest_counts_and_schema(ds, capsys):
    m = json.loads((ds / "manifest.json").read_text())
    m["shards"][1]["samples"] = 9
    (ds / "manifest.json").write_text(json.dumps(m))
    code, out = cli(capsys, "validate", str(ds))
    assert code == 1 and "shards/shard-000001.tar: counts: 8 samples, manifest says 9" in out
    m["shards"][1]["sha256"] = "nothex"
    (ds / "manifest.json").write_text(json.dumps(m))
    code, out = cli(capsys, "validate", str(ds))
    assert code == 1 and "manifest schema violated at shards/1/sha256" in out


def test_manifest_from_a_newer_schema_version(ds, capsys):
    m = json.loads((ds / "manifest.json").read_text())
    (ds / "manifest.json").write_text(json.dumps(dict(m, schema_version=7)))
    for verb in ("validate", "stats", "inspect"):
        code, out = cli(capsys, verb, str(ds))
        assert code != 0 and "schema version 7 is newer than this dustdata reads (1); upgrade dustdata" in out
        assert len(out.strip().splitlines()) <= 2


def test_episode_split_over_two_shards(ds, shardtools, capsys):
    # t >= 3 of the first episode moves to the head of the second shard.
    moved = [m for m in shardtools.read(ds / "shards" / "shard-000000.tar") if m[0] >= f"{KEY}."]
    shardtools.rewrite(ds, 0, lambda ms: [m for m in ms if m not in moved])
    shardtools.rewrite(ds, 1, lambda ms: moved + ms)
    code, out = cli(capsys, "validate", str(ds))
    assert code == 1 and "episode synthetic_000_00000 also in shards/shard-000000.tar (episodes must not span shards)" in out


def test_unknown_embodiment_and_empty_episode_at_convert(tmp_path, capsys):
    code, out = cli(capsys, "convert", "synthetic", "-o", str(tmp_path / "x"), "--embodiment", "franka")
    import schemas

    names = ", ".join(sorted(schemas.registered_embodiments()))
    assert "franka_fr3_joint" in names and code == 2 and out.strip().splitlines() == [
        f"dustdata: error: unknown embodiment 'franka': use one of {names} or a path to an embodiment JSON file"]
    code, out = cli(capsys, "convert", "synthetic", "-o", str(tmp_path / "y"), "--frames", "0")
    assert code == 2 and len(out.strip().splitlines()) == 1 and "at least one sample" in out
    assert not (tmp_path / "y" / "manifest.json").exists()
