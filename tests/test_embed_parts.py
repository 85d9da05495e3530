"""`dustdata embed --part I/N`, `--finish` and torchrun: parts write disjoint files and no manifest, a killed
part resumes, the finish checks the parts, and the result is byte-identical to a single-process embed."""
import json
import os
import subprocess
import sys

import pytest

from conftest import files_of, kill_midway, rewrite_shard
from dustdata import cli
from dustdata.embed.parts import PARTS_DIR, parse_part, share
from dustdata.embed.run import embed
from dustdata.shards.manifest import load_manifest
from dustdata.validate import validate


@pytest.fixture
def ds(make_dataset):
    return make_dataset(episodes=7, frames=3, max_shard_samples=3)  # one episode per shard: 7 shards


@pytest.fixture
def whole(ds, tmp_path):
    embed(ds, tmp_path / "whole")
    return files_of(tmp_path / "whole")


@pytest.fixture
def whole_one_thread(ds, tmp_path):
    """The single-process embed at one torch thread, as torchrun gives each rank: a float reduction's bits
    (the text model's) depend on the thread count, so byte-identity holds between runs with the same one."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        embed(ds, tmp_path / "whole1")
    finally:
        torch.set_num_threads(threads)
    return files_of(tmp_path / "whole1")


def run_cli(args, capsys):
    rc = cli.main([str(a) for a in args])
    out = capsys.readouterr()
    return rc, out.out.strip(), out.err.strip()


def test_share_is_round_robin_and_zero_based():
    assert [share(i, 3, 7) for i in range(3)] == [[0, 3, 6], [1, 4], [2, 5]]
    assert share(3, 4, 3) == []  # more parts than shards: a part may have nothing to do
    assert parse_part("2/3") == (2, 3) and parse_part(" 0 / 1 ") == (0, 1)


def test_three_parts_then_finish_are_byte_identical_to_one_process(ds, tmp_path, whole, capsys):
    out = tmp_path / "parts"
    for i in (2, 0, 1):  # any order
        rc, said, err = run_cli(["embed", ds, "-o", out, "--part", f"{i}/3"], capsys)
        assert rc == 0, err
        assert f"part {i}/3" in said and "--finish" in said
        assert not (out / "manifest.json").exists() and not (out / ".dustdata-progress.json").exists()
    records = {i: json.loads((out / PARTS_DIR / f"part-{i}-of-3.json").read_text()) for i in range(3)}
    assert [[s["index"] for s in records[i]["shards"]] for i in range(3)] == [[0, 3, 6], [1, 4], [2, 5]]
    listed = {s["path"]: s for r in records.values() for s in r["shards"]}
    manifest = json.loads(whole["manifest.json"])
    for j, s in enumerate(manifest["shards"]):  # the very paths, hashes and counts one process writes
        assert dict(listed[s["path"]], index=j) == dict(s, index=j)
    assert sorted(set().union(*(r["instructions"] for r in records.values()))) == \
        sorted(json.loads(whole["instructions.json"]))
    assert records[0]["embedder"] == records[1]["embedder"] and records[0]["embedder"]["name"] == "tiny"
    assert not list(out.rglob("*.progress.json")) and not list(out.rglob("*.tmp"))

    rc, said, err = run_cli(["embed", ds, "-o", out, "--finish"], capsys)
    assert rc == 0, err
    assert "21 samples x 2 cameras embedded with tiny" in said
    assert files_of(out) == whole  # every file: shards, manifest, instruction table, parquet; no .parts left
    assert validate(out) == []
    # Finishing again, or re-running a part, does nothing.
    assert run_cli(["embed", ds, "-o", out, "--finish"], capsys)[0] == 0
    assert run_cli(["embed", ds, "-o", out, "--part", "1/3"], capsys)[0] == 0
    assert files_of(out) == whole


def test_a_killed_part_resumes_to_identical_bytes(make_dataset, tmp_path):
    ds = make_dataset(episodes=12, frames=5, max_shard_samples=5)  # 12 shards: part 0/2 has 6
    embed(ds, tmp_path / "whole")
    out = tmp_path / "parts"
    args = [sys.executable, "-m", "dustdata", "embed", str(ds), "--part", "0/2"]
    kill_midway(args, out, shards=1, journal=f"{PARTS_DIR}/part-0-of-2.progress.json")
    journal = json.loads((out / PARTS_DIR / "part-0-of-2.progress.json").read_text())
    assert 1 <= len(journal["shards"]) < 6 and not (out / PARTS_DIR / "part-0-of-2.json").exists()
    # The other part runs meanwhile; then the killed one again, resuming after its journal.
    assert cli.main(["embed", str(ds), "-o", str(out), "--part", "1/2"]) == 0
    assert cli.main(["embed", str(ds), "-o", str(out), "--finish"]) == 2  # 0/2 is not done
    assert cli.main(["embed", str(ds), "-o", str(out), "--part", "0/2"]) == 0
    assert cli.main(["embed", str(ds), "-o", str(out), "--finish"]) == 0
    assert files_of(out) == files_of(tmp_path / "whole")


def test_finish_names_missing_and_interrupted_parts(ds, tmp_path, capsys):
    out = tmp_path / "parts"
    rc, _, err = run_cli(["embed", ds, "-o", out, "--finish"], capsys)
    assert rc == 2 and len(err.splitlines()) == 1 and "no parts" in err and "--part I/N" in err
    assert run_cli(["embed", ds, "-o", out, "--part", "0/3"], capsys)[0] == 0
    (out / PARTS_DIR / "part-2-of-3.progress.json").write_text("{}")  # as a part killed before its first shard
    rc, _, err = run_cli(["embed", ds, "-o", out, "--finish"], capsys)
    assert rc == 2 and len(err.splitlines()) == 1
    assert "2 of 3 parts not done" in err and "1/3" in err and "2/3 (interrupted" in err and "0/3" not in err
    assert not (out / "manifest.json").exists()


def test_a_part_made_otherwise_is_refused_naming_it(ds, tmp_path, whole, capsys):
    out = tmp_path / "parts"
    for i in range(3):
        assert run_cli(["embed", ds, "-o", out, "--part", f"{i}/3"] + (["--cameras", "side"] if i == 1 else []),
                       capsys)[0] == 0
    rc, _, err = run_cli(["embed", ds, "-o", out, "--finish"], capsys)
    assert rc == 2 and len(err.splitlines()) == 1
    assert "part 1/3" in err and "cameras side)" in err and "cameras side,wrist)" in err
    assert not (out / "manifest.json").exists()
    # Another embedder (another weights hash) in part 2's record.
    record = out / PARTS_DIR / "part-2-of-3.json"
    rec = json.loads(record.read_text())
    rec["settings"]["embedder"]["weights_sha256"] = rec["embedder"]["weights_sha256"] = "f" * 64
    record.write_text(json.dumps(rec))
    # Re-running part 1 the finish's way is refused without --force (its record says otherwise), done with it.
    rc, _, err = run_cli(["embed", ds, "-o", out, "--part", "1/3"], capsys)
    assert rc == 2 and len(err.splitlines()) == 1 and "part 1/3" in err and "--force" in err
    assert run_cli(["embed", ds, "-o", out, "--part", "1/3", "--force"], capsys)[0] == 0
    rc, _, err = run_cli(["embed", ds, "-o", out, "--finish"], capsys)
    assert rc == 2 and len(err.splitlines()) == 1 and "part 2/3" in err and "weights ffffffffffff" in err
    assert run_cli(["embed", ds, "-o", out, "--part", "2/3", "--force"], capsys)[0] == 0
    assert run_cli(["embed", ds, "-o", out, "--finish"], capsys)[0] == 0
    assert files_of(out) == whole


def test_a_done_part_whose_shard_went_missing_is_redone_with_force(ds, tmp_path, capsys):
    out = tmp_path / "parts"
    assert run_cli(["embed", ds, "-o", out, "--part", "0/2"], capsys)[0] == 0
    shard = out / "shards" / "shard-000002.tar"
    want = shard.read_bytes()
    shard.unlink()
    rc, _, err = run_cli(["embed", ds, "-o", out, "--part", "0/2"], capsys)
    assert rc == 2 and len(err.splitlines()) == 1 and "shard-000002.tar" in err and "--force" in err
    assert run_cli(["embed", ds, "-o", out, "--part", "0/2", "--force"], capsys)[0] == 0
    assert shard.read_bytes() == want


@pytest.mark.parametrize("args, to, says", [
    (["--part", "0/2", "--finish"], "new", "--part and --finish exclude each other"),
    (["--part", "0/2"], "none", "in-place embedding cannot be split"),
    (["--finish"], "none", "in-place embedding cannot be split"),
    (["--part", "0/2"], "source", "in-place embedding cannot be split"),
    (["--part", "2/2"], "new", "I must be in 0..1"),
    (["--part", "1"], "new", "--part must be I/N"),
    (["--part", "a/b"], "new", "--part must be I/N"),
    (["--part", "0/0"], "new", "N must be at least 1"),
])
def test_bad_part_arguments_are_refused_in_one_line(ds, tmp_path, capsys, args, to, says):
    out = tmp_path / "o"
    argv = ["embed", ds] + args + {"new": ["-o", out], "none": [], "source": ["-o", ds]}[to]
    rc, _, err = run_cli(argv, capsys)
    assert rc == 2 and len(err.splitlines()) == 1 and says in err, err
    assert not out.exists() and load_manifest(ds)["embedder"] is None and not (ds / PARTS_DIR).exists()


def test_parts_of_another_split_and_a_plain_embed_are_refused(ds, tmp_path, capsys):
    out = tmp_path / "parts"
    assert run_cli(["embed", ds, "-o", out, "--part", "0/3"], capsys)[0] == 0
    rc, _, err = run_cli(["embed", ds, "-o", out, "--part", "0/2"], capsys)
    assert rc == 2 and len(err.splitlines()) == 1 and "split into 3" in err and "--part 0/3" in err
    rc, _, err = run_cli(["embed", ds, "-o", out], capsys)
    assert rc == 2 and len(err.splitlines()) == 1 and "--finish" in err


def torchrun(args, cwd, timeout=300):
    env = dict(os.environ, DUSTDATA_QUIET="1", OMP_NUM_THREADS="1")
    for var in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(var, None)
    return subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
                           "-m", "dustdata", "embed"] + [str(a) for a in args],
                          cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


def test_torchrun_ranks_take_the_parts_and_rank_0_finishes(ds, tmp_path, whole_one_thread):
    out = tmp_path / "ranks"
    proc = torchrun([ds, "-o", out], tmp_path)
    said = proc.stdout + proc.stderr   # the ranks' lines, as torchrun relays them
    assert proc.returncode == 0, said[-3000:]
    assert "part 1/2: 3 shards" in said and "21 samples x 2 cameras embedded" in said, said[-3000:]
    assert files_of(out) == whole_one_thread


def test_torchrun_a_failed_part_stops_every_rank_with_its_error(ds, tmp_path):
    def corrupt(members):
        return [(n, b"not a jpeg" if n.endswith(".wrist.jpg") else d) for n, d in members]

    rewrite_shard(ds, 1, corrupt)  # shard 1: part 1/2's
    out = tmp_path / "ranks"
    proc = torchrun([ds, "-o", out], tmp_path)
    assert proc.returncode != 0
    errors = [line for line in proc.stderr.splitlines() if line.startswith("dustdata: error:")]
    assert any("shard-000001.tar" in e and "wrist.jpg" in e for e in errors), proc.stderr[-3000:]
    assert any("part 1/2 failed" in e for e in errors), proc.stderr[-3000:]
    assert not (out / "manifest.json").exists() and (out / PARTS_DIR / "part-0-of-2.json").is_file()


def test_embed_help_lists_part_and_finish(capsys):
    with pytest.raises(SystemExit):
        cli.main(["embed", "--help"])
    out = capsys.readouterr().out
    assert "--part I/N" in out and "--finish" in out and "0-based" in out and "torchrun" in out
