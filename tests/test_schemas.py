import json

import pytest
import yaml

import schemas
from dustdata.embodiment import Embodiment

ISSUE_TOPIC_MAP = """
embodiment: franka_fr3_joint
rate_hz: 15
time: header
tolerance_ms: 50
instruction: "pick up the cube and place it in the bowl"
cameras:
  side:  {topic: /cam_side/image_raw}
  wrist: {topic: /cam_wrist/image_raw/compressed}
  resize: [224, 224]
state:
  - {topic: /joint_states, joints: [fr3_joint1, fr3_joint2, fr3_joint3, fr3_joint4, fr3_joint5, fr3_joint6, fr3_joint7]}
  - {topic: /gripper/width, field: data, binarize: 0.04}
action:
  from: next_state
split: {gap_s: 1.0}
"""


def test_registry_has_the_design_embodiments_with_their_dims():
    dims = {n: (Embodiment.resolve(n).state_dim, Embodiment.resolve(n).action_dim) for n in
            schemas.registered_embodiments()}
    assert dims["franka_fr3_joint"] == (8, 8)
    assert dims["widowx_bridge"] == (7, 7)
    assert dims["gr1_fourier"] == (29, 29)
    assert dims["human_hands_fourier"][1] == 9 + 9 + 6 + 6
    assert dims["video_only"] == (0, 0) and not Embodiment.resolve("video_only").has_action
    ids = [Embodiment.resolve(n).id for n in schemas.registered_embodiments()]
    assert len(set(ids)) == len(ids), "embodiment ids must be unique and stable"
    assert Embodiment.resolve("widowx_bridge").rate_hz == 5
    design = ("franka_fr3_joint", "widowx_bridge", "gr1_fourier", "human_hands_fourier", "video_only")
    assert all(Embodiment.resolve(n).k == 16 for n in design)
    assert Embodiment.resolve("dustbench_cartesian").k == Embodiment.resolve("dustbench_arm").k == 8


def test_every_shipped_schema_is_valid_draft_2020_12():
    for name in schemas.SCHEMA_NAMES:
        doc = schemas.schema(name)
        assert doc["$schema"] == "https://json-schema.org/draft/2020-12/schema"


def test_user_embodiment_from_a_json_file(tmp_path):
    spec = dict(Embodiment.resolve("franka_fr3_joint").spec, name="my_ur5", id=77, cameras=["top"])
    path = tmp_path / "my_ur5.json"
    path.write_text(json.dumps(spec))
    emb = Embodiment.resolve(str(path))
    assert (emb.name, emb.id, emb.cameras, emb.state_dim) == ("my_ur5", 77, ["top"], 8)


def test_bad_embodiment_file_is_refused_with_the_field(tmp_path):
    spec = dict(Embodiment.resolve("franka_fr3_joint").spec)
    spec["state"] = [{"name": "joint_pos", "dim": 0, "kind": "absolute", "norm": "min_max"}]
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(spec))
    with pytest.raises(schemas.SchemaError, match=r"bad.json: embodiment schema violated at state/0/dim"):
        Embodiment.resolve(str(path))


def test_unknown_embodiment_name_lists_the_known_ones():
    with pytest.raises(schemas.SchemaError, match="unknown embodiment 'franka'.*franka_fr3_joint"):
        Embodiment.resolve("franka")


def test_topic_map_schema_accepts_the_documented_config_and_names_a_bad_key():
    config = yaml.safe_load(ISSUE_TOPIC_MAP)
    schemas.validate(config, "topic_map")
    config["state"][0]["jionts"] = config["state"][0].pop("joints")
    with pytest.raises(schemas.SchemaError, match="state/0"):
        schemas.validate(config, "topic_map", "map.yaml")
    with pytest.raises(schemas.SchemaError, match="rate_hz"):
        schemas.validate(dict(yaml.safe_load(ISSUE_TOPIC_MAP), rate_hz="fast"), "topic_map")
