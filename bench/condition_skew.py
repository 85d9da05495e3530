"""Does a policy see at evaluation what it was trained on? (bench/DIAGNOSIS.md, note 20)

For the first --samples samples of a dataset, the policy's live condition path (its frozen tower on the
JPEG-decoded frame of each camera, its text encoder on the instruction string) against the tokens stored
in the dataset by `dustdata embed`, which the trainer reads. Prints one JSON object: per camera and for
the instruction, the largest mean relative difference over the samples (0: the same numbers).

    python bench/condition_skew.py out/diag/runs/dust-vision-budget_demos100-s0 out/diag/data/robot_heldout
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main() -> int:
    import cv2
    from safetensors.numpy import load_file

    from dustdata.samples import decode_npy
    from dustdata.shards.manifest import load_manifest
    from dustdata.shards.rewrite import read_samples
    from pipelines.condition import pool_grid
    from pipelines.evaluate import resolve
    from pipelines.policy import Policy

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", type=Path, help="a training run with a frozen-tower condition")
    p.add_argument("dataset", type=Path, help="an embedded dataset (the run's, or held-out demos embedded alike)")
    p.add_argument("--samples", type=int, default=20)
    args = p.parse_args()
    policy = Policy.load(resolve(args.run)[0])
    if policy.layout.pixels is not None or policy.layout.scene is not None or policy.layout.vlm is not None:
        raise SystemExit(f"{args.run}: not a frozen-tower condition ({policy.layout})")
    m = load_manifest(args.dataset)
    table = load_file(args.dataset / m["embedder"]["instructions"]["path"])
    index = json.loads((args.dataset / m["embedder"]["instructions"]["index"]).read_text())
    rel = lambda a, b: float(np.abs(a - b).mean() / (np.abs(b).mean() + 1e-12))  # noqa: E731
    worst: dict[str, float] = {}
    n = 0
    for shard in m["shards"]:
        for _, s in read_samples(args.dataset / shard["path"], lambda k, x: True):
            for cam in policy.layout.cameras:
                if f"{cam}.jpg" not in s:
                    continue
                frame = cv2.imdecode(np.frombuffer(s[f"{cam}.jpg"], np.uint8), cv2.IMREAD_COLOR)[..., ::-1].copy()
                live = policy.tower.pooled(frame[None])[0]
                stored = pool_grid(decode_npy(s[f"{cam}.emb.npy"]).astype(np.float32), int(np.sqrt(len(live))))
                worst[cam] = max(worst.get(cam, 0.0), rel(live, stored))
            text = s["instruction.txt"].decode()
            tokens, mask = policy._text(text)
            k = int(mask.sum())
            worst["instruction"] = max(worst.get("instruction", 0.0), rel(tokens[:k], table["tokens"][index[text]][:k]))
            n += 1
            if n == args.samples:
                print(json.dumps({"samples": n, "largest_mean_relative_difference": worst}))
                return 0
    print(json.dumps({"samples": n, "largest_mean_relative_difference": worst}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
