"""Privileged scene state: what the simulator knows and the cameras must recover, as condition tokens.

    tokens, mask = observe(env)          # float32 [MAX_OBJECTS, DIM], bool [MAX_OBJECTS]
    annotate("data/robot", "data/robot-privileged")   # the dataset again, + {key}.privileged.npy per sample

One token per object of the task's scene: the task (one-hot), the object's kind and role (one-hot),
its position (centred on the workspace, in dm), the sine and cosine of its yaw, and its joint as a
fraction of its travel (a drawer's slide over 14 cm, a button cap's over 1 cm). The role says which object the instruction names
(`target`), where it must go (`goal`), or neither (`other`): the token set carries everything the
instruction and the frames do, with no perception left to learn. A policy trained on it is the
privileged ceiling of the same head and data (bench/diagnose.py). The last channel is 1 on real
tokens; padding tokens are all zero.

`binding=True` (`observe`, `annotate`) writes a second ceiling between that one and vision: each object's
colour in place of its role, plus one last token holding the instruction's named colours (the object to act
on, then where it goes) as one-hots. Positions stay exact, so what is left to learn is the instruction's
binding alone: which object the named colour picks out.

`binding="text"` is the same objects with the instruction as MiniLM's token states instead (up to TEXT_TOKENS
tokens, each with its `instruction` feature 1 and the text model's channels; the condition a vision policy reads
its instruction from): the rung between `binding` (the named colours as clean one-hots) and vision, where only the
frames are left to perceive. `binding="words"` has the same rows as one-hots of each word in WORDS (the task
templates' words and the colours) and of its place: the representation at its most separable, the layout the
same.

`annotate` gets the states by replaying each recorded episode in DustBench: the episode's seed and
task (from its source file `<task>_<seed>.mcap`) lay out the scene, and the recorded actions are
executed one per control step. The replayed robot state is checked against the recorded one at every
step, so a dataset that does not replay (another simulator version, a misaligned action) is refused
with the episode and step rather than annotated with the wrong scene.
"""
from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np

from dustdata.sim.dustbench.scene import COLOURS as PALETTE
from dustdata.sim.dustbench.tasks import TASK_LIST, free_qpos, joint_q, yaw_of

KINDS = ("cube", "bowl", "drawer", "block", "zone", "button")
ROLES = ("target", "goal", "other")
TASK_NAMES = tuple(t.name for t in TASK_LIST)
MAX_OBJECTS = 5
CENTRE = np.array([0.45, 0.0, 0.0])
FEATURES = (*(f"task:{t}" for t in TASK_NAMES), *(f"kind:{k}" for k in KINDS), *(f"role:{r}" for r in ROLES),
            "x_dm", "y_dm", "z_dm", "sin_yaw", "cos_yaw", "joint", "valid")
DIM = len(FEATURES)
COLOURS = tuple(PALETTE)
# `binding`: the same objects with their colour instead of their role, and one more token, the instruction's
# named colours (slot 0: the object to act on, slot 1: where it goes), so the head must match a colour named
# in the instruction to an object's colour: the instruction's binding, with no perception left to learn
BINDING_FEATURES = (*(f"task:{t}" for t in TASK_NAMES), *(f"kind:{k}" for k in KINDS),
                    *(f"colour:{c}" for c in COLOURS), "instruction", *(f"named{i}:{c}" for i in (0, 1) for c in COLOURS),
                    "x_dm", "y_dm", "z_dm", "sin_yaw", "cos_yaw", "joint", "valid")
BINDING_DIM = len(BINDING_FEATURES)
BINDING_TOKENS = MAX_OBJECTS + 1
# `binding="text"`: the instruction as the text model's token states (MiniLM, 384 channels), "valid" kept last
TEXT_TOKENS, TEXT_DIM = 16, 384
BINDING_TEXT_FEATURES = (*(f for f in BINDING_FEATURES if not f.startswith("named") and f != "valid"),
                         *(f"text:{i}" for i in range(TEXT_DIM)), "valid")
BINDING_TEXT_DIM = len(BINDING_TEXT_FEATURES)
BINDING_TEXT_TOKENS = MAX_OBJECTS + TEXT_TOKENS
# `binding="words"`: the instruction as its words, each a one-hot over DustBench's vocabulary (every word of the
# task templates and the colours) and of its place in the sentence: what a policy learns from when its text
# encoder is a learned word embedding instead of a frozen model's states (the text rung's control)
WORDS = tuple(sorted({w for t in TASK_LIST for w in re.sub(r"\{\w+\}", " ", t.template).split()}
                     | {"open", "close"} | set(COLOURS)))
BINDING_WORDS_FEATURES = (*(f for f in BINDING_FEATURES if not f.startswith("named") and f != "valid"),
                          *(f"word:{w}" for w in WORDS), "word:<unknown>", *(f"place:{i}" for i in range(TEXT_TOKENS)),
                          "valid")
BINDING_WORDS_DIM = len(BINDING_WORDS_FEATURES)
SCENES = {False: (MAX_OBJECTS, DIM), True: (BINDING_TOKENS, BINDING_DIM),
          "text": (BINDING_TEXT_TOKENS, BINDING_TEXT_DIM), "words": (BINDING_TEXT_TOKENS, BINDING_WORDS_DIM)}
MEMBER = "privileged.npy"
TRAVEL = {"drawer": 0.14, "button": 0.01}   # m: what `joint` is a fraction of
REPLAY_TOL = 2e-3   # m (or closure): the largest gap allowed between a replayed and a recorded state


class PrivilegedError(ValueError):
    """A dataset cannot be annotated; one line naming the episode and step."""


def _objects(env) -> list[tuple[str, str, np.ndarray, float, float]]:
    """(kind, role, xyz, yaw, joint) of every object of the scene, in a fixed order per task."""
    lay, task = env.layout, env.task

    def free(name: str):
        pose = free_qpos(env, name)
        return pose[:3].copy(), yaw_of(pose[3:])

    def fixed(xy) -> np.ndarray:
        return np.array([*xy, 0.0])

    out = []
    if task == "pick_place_bowl":
        for i in range(len(lay["cubes"])):
            xyz, yaw = free(f"cube{i}")
            out.append(("cube", "target" if i == lay["target"] else "other", xyz, yaw, 0.0))
        for i, xy in enumerate(lay["bowls"]):
            out.append(("bowl", "goal" if i == lay["bowl"] else "other", fixed(xy), 0.0, 0.0))
    elif task == "stack_cube":
        for i in range(len(lay["cubes"])):
            xyz, yaw = free(f"cube{i}")
            role = "target" if i == lay["target"] else "goal" if i == lay["bottom"] else "other"
            out.append(("cube", role, xyz, yaw, 0.0))
    elif task in ("open_drawer", "close_drawer"):
        for i, xy in enumerate(lay["cabinets"]):
            out.append(("drawer", "target" if i == lay["target"] else "other", fixed(xy), 0.0,
                        joint_q(env, f"drawer{i}")))
    elif task == "push_zone":
        for i in range(2):
            xyz, yaw = free(f"block{i}")
            out.append(("block", "target" if i == lay["target"] else "other", xyz, yaw, 0.0))
        for i, xy in enumerate(lay["zones"]):
            out.append(("zone", "goal" if i == lay["zone"] else "other", fixed(xy), 0.0, 0.0))
    elif task == "press_button":
        for i, xy in enumerate(lay["buttons"]):
            out.append(("button", "target" if i == lay["target"] else "other", fixed(xy), 0.0,
                        joint_q(env, f"button{i}")))
    else:
        raise PrivilegedError(f"no privileged state for task {task!r}")
    return out


def _colours(env) -> list[str]:
    """The colour of every object of `_objects(env)`, in its order."""
    lay, task = env.layout, env.task
    if task == "pick_place_bowl":
        return [*lay["cube_colours"], *lay["bowl_colours"]]
    if task == "stack_cube":
        return list(lay["cube_colours"])
    if task == "push_zone":
        return [*lay["block_colours"], *lay["zone_colours"]]
    return list(lay["colours"])   # drawers, buttons


def scene_binding(shape) -> bool | str:
    """Which scene tokens a policy trained on tokens of this shape reads: False (roles), True (the named colours) or
    "text" (the instruction's MiniLM tokens) or "words" (its words as one-hots)."""
    for binding, want in SCENES.items():
        if tuple(shape) == want:
            return binding
    raise PrivilegedError(f"no DustBench scene tokens have shape {list(shape)} ({', '.join(map(str, SCENES.values()))})")


def observe(env, binding: bool | str = False) -> tuple[np.ndarray, np.ndarray]:
    """The scene now as (tokens float32 [MAX_OBJECTS, DIM], mask bool [MAX_OBJECTS]); with `binding`,
    [BINDING_TOKENS, BINDING_DIM] of BINDING_FEATURES (colours, no roles, and the instruction's token last); with
    `binding="text"`, [BINDING_TEXT_TOKENS, BINDING_TEXT_DIM] (the instruction as MiniLM's token states); with
    `binding="words"`, [BINDING_TEXT_TOKENS, BINDING_WORDS_DIM] (its words and their places as one-hots)."""
    if binding in ("text", "words"):
        return _observe_binding_text(env, binding)
    if binding:
        return _observe_binding(env)
    tokens = np.zeros((MAX_OBJECTS, DIM), np.float32)
    task = TASK_NAMES.index(env.task)
    nk, nr = len(TASK_NAMES), len(KINDS)
    for j, (kind, role, xyz, yaw, q) in enumerate(_objects(env)):
        row = tokens[j]
        row[task] = 1
        row[nk + KINDS.index(kind)] = 1
        row[nk + nr + ROLES.index(role)] = 1
        row[-7:-4] = (np.asarray(xyz) - CENTRE) * 10
        row[-4:-2] = math.sin(yaw), math.cos(yaw)
        row[-2] = q / TRAVEL.get(kind, 1.0)
        row[-1] = 1
    return tokens, tokens[:, -1] > 0.5


def _observe_binding(env) -> tuple[np.ndarray, np.ndarray]:
    col = {f: i for i, f in enumerate(BINDING_FEATURES)}
    tokens = np.zeros((BINDING_TOKENS, BINDING_DIM), np.float32)
    task = col[f"task:{env.task}"]
    for j, ((kind, _, xyz, yaw, q), colour) in enumerate(zip(_objects(env), _colours(env))):
        row = tokens[j]
        row[[task, col[f"kind:{kind}"], col[f"colour:{colour}"]]] = 1
        row[col["x_dm"]:col["z_dm"] + 1] = (np.asarray(xyz) - CENTRE) * 10
        row[col["sin_yaw"]], row[col["cos_yaw"]] = math.sin(yaw), math.cos(yaw)
        row[col["joint"]] = q / TRAVEL.get(kind, 1.0)
        row[-1] = 1
    named = tokens[-1]   # the instruction: its colour words in order (target, then goal)
    named[[task, col["instruction"], col["valid"]]] = 1
    for i, colour in enumerate(list(env.layout["words"].values())[:2]):
        named[col[f"named{i}:{colour}"]] = 1
    return tokens, tokens[:, -1] > 0.5


_TEXT = None   # the text model, loaded once per process


def _instruction_tokens(instruction: str) -> np.ndarray:
    """MiniLM's token states of the instruction (float32 [n <= TEXT_TOKENS, TEXT_DIM]), as `dustdata embed` stores them."""
    global _TEXT
    if _TEXT is None:
        from dustdata.embed import load_text

        _TEXT = load_text()
        if _TEXT.dim != TEXT_DIM:
            raise PrivilegedError(f"the text model has {_TEXT.dim} channels, the text binding tokens {TEXT_DIM}")
    got = _TEXT.embed([instruction])
    return got["tokens"][0][got["mask"][0]][:TEXT_TOKENS].astype(np.float32)


def _observe_binding_text(env, binding: str = "text") -> tuple[np.ndarray, np.ndarray]:
    features = BINDING_TEXT_FEATURES if binding == "text" else BINDING_WORDS_FEATURES
    col = {f: i for i, f in enumerate(features)}
    tokens = np.zeros((BINDING_TEXT_TOKENS, len(features)), np.float32)
    objects, _ = _observe_binding(env)
    old = {f: i for i, f in enumerate(BINDING_FEATURES)}
    shared = [f for f in features if f in old]
    tokens[:MAX_OBJECTS, [col[f] for f in shared]] = objects[:MAX_OBJECTS, [old[f] for f in shared]]
    if binding == "text":
        words = _instruction_tokens(env.instruction)
    else:   # one row per word: its one-hot in the vocabulary and its place
        said = env.instruction.lower().split()[:TEXT_TOKENS]
        words = np.zeros((len(said), len(features)), np.float32)
        for i, w in enumerate(said):
            words[i, [col.get(f"word:{w}", col["word:<unknown>"]), col[f"place:{i}"]]] = 1
    rows = tokens[MAX_OBJECTS:MAX_OBJECTS + len(words)]
    rows[:, [col[f"task:{env.task}"], col["instruction"], col["valid"]]] = 1
    if binding == "text":
        rows[:, col["text:0"]:col["text:0"] + TEXT_DIM] = words
    else:
        rows += words
    return tokens, tokens[:, -1] > 0.5


SOURCE = re.compile(r"(?P<task>[a-z_]+)_(?P<seed>\d+)\.mcap$")


def episode_source(source: str) -> tuple[str, int]:
    """`<task>_<seed>.mcap` (the recorder's name) -> (task, seed)."""
    m = SOURCE.search(Path(source).name)
    if m is None or m["task"] not in TASK_NAMES:
        raise PrivilegedError(f"{source}: not a DustBench recording name (<task>_<seed>.mcap)")
    return m["task"], int(m["seed"])


def replay(task: str, embodiment: str, seed: int, states: np.ndarray, actions: np.ndarray, where: str = "",
           binding: bool | str = False) -> tuple[np.ndarray, np.ndarray]:
    """Replay one recorded episode (states [T, d_s], actions [T, d_a]: the ones taken at each step) ->
    the privileged tokens [T, MAX_OBJECTS, DIM] and masks [T, MAX_OBJECTS] seen at each step."""
    from dustdata.sim.dustbench.env import make_env

    env = make_env(task, embodiment, seed)
    try:
        env.reset(render=False)
        tokens, masks = [], []
        for t in range(len(states)):
            gap = float(np.max(np.abs(env.state() - states[t])))
            if gap > REPLAY_TOL:
                raise PrivilegedError(f"{where}: step {t}: the replayed state differs from the recorded one by "
                                      f"{gap:.4f} (tolerance {REPLAY_TOL}); the recording does not replay here")
            tok, mask = observe(env, binding)
            tokens.append(tok)
            masks.append(mask)
            env.step(actions[t], render=False)
    finally:
        env.close()
    return np.stack(tokens), np.stack(masks)


def annotate(dataset, out, binding: bool | str = False) -> dict:
    """Write `dataset` again into `out` with `{key}.privileged.npy` (float16 [MAX_OBJECTS, DIM]) per sample;
    with `binding`, the colour-and-instruction tokens instead (float16 [BINDING_TOKENS, BINDING_DIM]); with
    `binding="text"`, the colours and the instruction's MiniLM tokens ([BINDING_TEXT_TOKENS, BINDING_TEXT_DIM])."""
    from dustdata.samples import decode_npy, encode_npy
    from dustdata.shards.manifest import read_episodes
    from dustdata.shards.rewrite import add_members

    rows = {r["uid"]: r for r in read_episodes(dataset)}

    def members(samples: list[tuple[str, dict[str, bytes]]]) -> list[dict[str, bytes]]:
        by_episode: dict[str, list[int]] = {}
        metas = [json.loads(m["meta.json"]) for _, m in samples]
        for j, meta in enumerate(metas):
            by_episode.setdefault(meta["episode"], []).append(j)
        out_members: list[dict[str, bytes]] = [{} for _ in samples]
        for episode, idx in by_episode.items():
            row = rows.get(episode)
            if row is None:
                raise PrivilegedError(f"{dataset}: episode {episode} is not in episodes.parquet")
            task, seed = episode_source(row["source"])
            states = np.stack([decode_npy(samples[j][1]["state.npy"]) for j in idx])
            actions = np.stack([decode_npy(samples[j][1]["action.npy"])[0] for j in idx])
            tokens, _ = replay(task, metas[idx[0]]["embodiment"], seed, states, actions,
                               where=f"{dataset}: episode {episode} ({Path(row['source']).name})", binding=binding)
            for j, tok in zip(idx, tokens):
                out_members[j] = {MEMBER: encode_npy(tok.astype(np.float16))}
        return out_members

    features = {False: FEATURES, True: BINDING_FEATURES, "text": BINDING_TEXT_FEATURES,
                "words": BINDING_WORDS_FEATURES}[binding]
    tokens, dim = SCENES[binding]
    info = {"source": "dustbench", "tokens": tokens, "dim": dim, "features": list(features),
            **({"binding": binding} if binding else {})}
    return add_members(dataset, out, members, manifest_update={"privileged": info},
                       desc="replaying for privileged state")
