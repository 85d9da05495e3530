"""Why do DustBench policies fail? Ceilings and probes, each number into bench/DIAGNOSIS.md.

  python bench/diagnose.py [--out out/diag] [--steps 1500] [--episodes 10] [--stages harness,ceiling,probes,openloop]

The same demos (25 per task, seeds 0..24, as the demo and bench/reproduce.py record them), the same
training budget (preset `small`, batch 32, lr 3e-4, --steps) and the same evaluation seeds (seed set 0,
--episodes per task) as the reproduction; one table per rung of the ladder:

  harness   the scripted expert closed loop on the evaluation seeds, and every recorded demo replayed
            through the policy path: its recorded chunks, normalized and de-normalized by the run's
            normalizer (the gripper binarized), executed open-loop for the evaluator's exec horizon and
            re-planned, in the evaluator's own rollout loop. A replay that fails, or whose state leaves
            the recorded one, is a bug in conversion, timing or normalization, not a learning problem.
  ceiling   `dust` and `groot_dit` trained on the frozen-tower condition (frames + instruction, as the
            reproduction) and on the privileged condition (ground-truth object poses, kinds and roles:
            dustdata/sim/dustbench/privileged.py), same data, steps and seeds; closed-loop success of each.
  probes    what the condition's frozen features hold: ridge and a small MLP from the frame tokens (side +
            wrist, grid 4 and 8) and the instruction's sentence vector to each object's xy, the named
            object's xy and the named object's identity; per task, fitted on the training demos and
            scored on held-out demos (seeds 30000.., other layouts).
  setprobe  the same targets read from the frame tokens as the head reads them, an unordered set: one
            cross-attention layer (the instruction's query) over the tokens, without and with each token's grid
            cell (`cond_positions`); the ridge and MLP above read the flattened tokens, so they know the order.
  openloop  held-out action MSE (normalized units, 4 Euler steps) of each trained policy.
  budget    `dust` (--models) on both conditions for --budget-steps (the issue's 30 minutes of 2 cores),
            keeping an EMA of the weights; each run evaluated with its raw and with its EMA weights.
  precision the privileged `dust` run evaluated with every object's position off by N(0, sigma) per episode
            (sigma 1, 2, 4, 6 cm): how precisely perception must place the objects, as an R^2 beside section 3's.
  replan    eval only: each --budget-variants vision run (EMA weights) re-planned every 1, 2 or 8 steps, and
            with ACT's temporal ensembling of overlapping chunks (`dustdata eval --ensemble`), and with one
            initial noise per episode (`--noise episode`); each --variants run re-planned every 2 and 1 steps.
  binding   the privileged `dust` with each object's colour in place of its role and the instruction's named
            colours as one more token (`dustbench privileged --binding`): the ceiling with binding left to learn.
  which     eval only: the privileged run and every budget vision run on the evaluation episodes, recording
            which object the gripper goes to: the named one, another of its kind, or none
            (bench/which_object.py): a policy that finds objects but not the named one shows there.
  first     eval only: the expert and each --variants run (vision, or a binding variant's privileged run) for the
            first 8 control steps of 30 episodes per task:
            which candidate the gripper sets off toward (`which_object.py --first`), the choice alone.
  choice    train each --variants run (vision), then only `first`: for a run trained on episode starts alone
            (a `starts` variant with "only"), which cannot finish a task but can choose.

Resumable: every finished piece (a run, an evaluation, a probe table) is kept under OUT and skipped;
its small result files are copied into bench/diagnosis/ (committed), from which `--report-only` rewrites
DIAGNOSIS.md, on any machine.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from phase_fit import chunk_errors, ensure_relative_stats  # noqa: E402  (bench/)
from pipelines.demo import FULL, ROBOT, Source, prepare  # noqa: E402

BASE = REPO / "bench" / "configs" / "joint_v1.toml"   # what every variant changes (the demo's finetune until note 72)

STAGES = ("harness", "ceiling", "probes", "openloop")   # and "horizon", "changes" (--variants), "budget", "replan",
                                                        # "precision", "binding", "which", "first", "choice"
MODELS = ("dust", "groot_dit")
CONDITIONS = ("vision", "privileged")
GRIDS = (4, 8)
HORIZONS = (1, 2, 8)   # exec horizons tried beside the default k // 2 = 4 (stage `horizon`)
# stage `precision`: the per-object position errors (sd, cm) given to the privileged policy
PRECISION_CM = (1.0, 2.0, 4.0, 6.0)
# stage `replan` (eval only, a budget run's EMA weights): exec horizons, then ACT's temporal ensembling
# (re-planning every step) with the weights exp(-M i) of these M
# (noise: the horizons run with one initial noise per episode)
REPLAN = {"horizons": (1, 8), "ensembles": (0.0, 0.5), "noise": (4, 8)}
REPLAN_VARIANTS = (2, 1)   # stage `replan` on a --variants run (its own weights): these exec horizons only
HELD_OUT_SEED = 30_000
# demos per task of the ladder's base data (seeds 0..24); its own, not the demo's (pipelines/demo.py FULL records 200
# since note 72, and the ladder's tables and `more_demos` count from 25)
DEMOS = 25
FIRST, FIRST_EPISODES = 8, 30   # stage `first`: the first 8 control steps of 30 episodes per task (the choice alone)
HANDOVER = 4   # stage `which`: the expert drives the first control steps of every episode, then the vision policy
LAMBDAS = (1.0, 10.0, 100.0, 1000.0, 10000.0)
PATCH_PIXELS = 24   # stage `setprobe`, tower `patches`: each frame's cells pooled to 24 / grid pixels per side
SET_PROBE = {"width": 64, "heads": 4, "lr": 2e-3, "batch": 256, "epochs": 60}   # stage `setprobe`
TOWER_FIT = {"steps": 1500, "batch_size": 64}   # dustdata tower fit's defaults otherwise (128 wide, 4 layers)
# One change each against `base` (the reproduction's recipe), the same for every model: name -> (tower, config).
# the recipe of the 400-demo raw-patch runs (section 4): 96 x 96 frames cut into 4 x 4 cells of 6 x 6 pixels, 4500
# steps; FUSE2: two self-attention layers over the condition at width 128; STARTS4: each episode's first 4 steps drawn
# again by a second entry of the same datasets, at weight 1
PATCHES400 = {"demos": 400, "frames": "patches", "frame_size": 96, "patch_grid": 4, "patch_pool": 6, "steps": 4500}
FUSE2 = {"cond_layers": 2, "cond_width": 128}
STARTS4 = {"steps": 4, "weight": 1.0}
VARIANTS = {"base": ("tiny", {}), "grid8": ("tiny", {"vision_grid": 8}), "mae": ("mae", {}),
            "mae_grid8": ("mae", {"vision_grid": 8}), "steps6000": ("tiny", {"steps": 6000}),
            # self-attention over Phi_t before the head (GR00T's vl_self_attention): the frame and instruction
            # tokens meet there, as a VLM's fused tokens would have; `small` has none
            "fuse2": ("tiny", {"arch": {"cond_layers": 2, "cond_width": 128}}),
            # 100 demos per task instead of 25 (seeds 25..99 added): 4x the layouts to learn where the named object is
            "demos100": ("tiny", {"demos": 100}),
            # both: on the binding ceiling, fusion with 4x the demos lifts 22% (fuse2) to ~48% (note 31)
            "fuse2_demos100": ("tiny", {"demos": 100, "arch": {"cond_layers": 2, "cond_width": 128}}),
            # ... on grid 8 (12 x 12 pixel patches instead of 24 x 24): fewer objects share a token (note 33)
            "fuse2_grid8_demos100": ("tiny", {"demos": 100, "vision_grid": 8,
                                              "arch": {"cond_layers": 2, "cond_width": 128}}),
            # the frozen frame and text features ZCA-whitened by the training data's statistics (`arch.cond_whiten`),
            # alone and with fuse2_demos100's change: a random tower's tokens are strongly anisotropic
            "white": ("tiny", {"arch": {"cond_whiten": True}}),
            # the frame tokens' grid cells given to the condition (`cond_positions`): attention over Phi_t is blind to
            # the order of its rows, so where in the frame a token lies reached the head only through the tower's
            # features (a linear read of the cell from one `tiny` token is right 84% of the time); alone, and with
            # fuse2_demos100's change
            "pos": ("tiny", {"cond_positions": True}),
            "fuse2_demos100_pos": ("tiny", {"demos": 100, "cond_positions": True,
                                            "arch": {"cond_layers": 2, "cond_width": 128}}),
            # ... for 3x the steps: binding through the instruction's words took 4500 steps on the binding ceiling
            # (12% -> 35%, `binding_words_fuse2_demos100_steps4500`)
            "fuse2_demos100_pos_steps4500": ("tiny", {"demos": 100, "cond_positions": True, "steps": 4500,
                                                      "arch": {"cond_layers": 2, "cond_width": 128}}),
            # the condition's frames as ViT's patch embedding of the raw 96 x 96 frame (`frames = "patches"`: 4 x 4
            # cells of 24 pixels, each area-averaged to 6 x 6, with its cell's position), a Linear trained with the
            # head, in place of the frozen random tower's tokens (effective rank 4.1 of 64, note 38); the world-model
            # target stays the `tiny` tokens. With fuse2_demos100_pos_steps4500's fusion, data and steps
            "patches_fuse2_demos100_steps4500": ("tiny", {"demos": 100, "frames": "patches", "frame_size": 96,
                                                          "patch_grid": 4, "patch_pool": 6, "steps": 4500,
                                                          "arch": {"cond_layers": 2, "cond_width": 128}}),
            # ... with the state dropped from half the samples (`state_dropout`, ChauffeurNet's past-motion dropout):
            # the vision policies set off toward a candidate at chance and then carry on (notes 24-25); without the
            # state a sample's way must come from the frames and the instruction
            "fuse2_demos100_pos_steps4500_sdrop50": ("tiny", {"demos": 100, "cond_positions": True, "steps": 4500,
                                                              "state_dropout": 0.5,
                                                              "arch": {"cond_layers": 2, "cond_width": 128}}),
            # ... on 400 demos per task (seeds 0..399): 4x the layouts again. A set readout of the named object fits the
            # training layouts and not new ones (notes 12, 40), and 4x the layouts lifted a readout from R^2 ~0.5 to
            # ~0.75 (note 22): memorizing 100 layouts per task may still be easier than learning the binding
            "fuse2_demos400_pos_steps4500": ("tiny", {"demos": 400, "cond_positions": True, "steps": 4500,
                                                      "arch": {"cond_layers": 2, "cond_width": 128}}),
            # the instruction as the query of a cross-attention over the frame tokens, its readout added to the text
            # tokens (`cond_query`): in bench/binding_probe.py (note 53), trained directly on the named object's
            # place, a reader whose query is the instruction chooses the named object on new layouts in 74% of them
            # from 400 layouts per task (58% from 100), two self-attention layers over cells and words in 62% (54%).
            # Raw patches, fusion, 400 demos per task, 4500 steps
            "query_patches_fuse2_demos400_steps4500": ("tiny", {**PATCHES400, "cond_query": True, "arch": FUSE2}),
            # ... with each cell's token FiLM'd by the instruction before the condition encoder (`frame_film`) in
            # place of the query: in bench/binding_probe.py the most sample-efficient reader of the three (trained on
            # the demos' own first 4 steps for 500 steps, 64% against the query's 54% and fusion's 50%)
            "film_patches_fuse2_demos400_steps4500": ("tiny", {**PATCHES400, "frame_film": True, "arch": FUSE2}),
            # ... query_patches_fuse2_demos400_steps4500 with each episode's first 4 steps weighted 5x in the action
            # loss (`start_weight`): 14% of the samples, 45% of the loss. In bench/binding_probe.py (note 54) the
            # query reader needs ~250k decision samples to choose in 68% of new layouts; the policy run sees ~20k
            "query_patches_fuse2_demos400_steps4500_start5": ("tiny", {**PATCHES400, "cond_query": True,
                                                                       "start_weight": 5.0, "start_steps": 4,
                                                                       "arch": FUSE2}),
            # ... film_patches_fuse2_demos400_steps4500 with each episode's first 4 steps drawn again by a second
            # mixture entry of the same datasets (`starts = 4`, weight 1: half of every batch, so ~57% of the samples
            # are first steps, ~82k decision samples in 4500 steps against ~20k). A weight made the ~20k louder
            # (query_..._start5, note 57); this gives more of them. In bench/binding_probe.py the FiLM'd reader
            # chose in 64% of new layouts after 500 steps of 128 (64k decision samples)
            "film_patches_fuse2_demos400_steps4500_starts4": ("tiny", {**PATCHES400, "frame_film": True,
                                                                       "starts": STARTS4, "arch": FUSE2}),
            # ... with the chunk also regressed from the condition alone (`arch.cond_aux = 1`: no state, a direct
            # gradient to the reader, as bench/binding_probe.py's readers are trained; the flow loss reaches the
            # reader only through the head)
            "film_patches_fuse2_demos400_steps4500_starts4_aux1": ("tiny", {**PATCHES400, "frame_film": True,
                                                                            "starts": STARTS4,
                                                                            "arch": {**FUSE2, "cond_aux": 1.0}}),
            # ... with the chunks relative to the state they start from (`action_frame = "relative"`) and the
            # regression at 10x the weight: the probe's own target inside the policy. In bench/binding_probe.py the
            # policy's condition path, regressed on the demos' 4-step displacement (standardized), chose in 71% of
            # new layouts after 64k first frames at the policy's batch and learning rate (note 60). Relative chunks
            # are that displacement rather than where the gripper is; in min-max units (a half-range of ~0.2 m) its
            # spread (~0.05 m) is ~4x smaller than standardized, and 10x the weight makes up for it
            "film_patches_fuse2_demos400_steps4500_starts4_rel_aux10": ("tiny", {**PATCHES400, "frame_film": True,
                                                                                 "action_frame": "relative",
                                                                                 "starts": STARTS4,
                                                                                 "arch": {**FUSE2, "cond_aux": 10.0}}),
            # ... with the regression counting only the first 4 steps of an episode (`arch.cond_aux_starts = 4`): the
            # decisions, as bench/binding_probe.py's readers are trained (on first frames only). Its head chose in 59%
            # of new layouts, the same condition path trained as a probe on first frames alone in 83% (note 62); the
            # later samples' chunks follow from the state the head does not see
            "film_patches_fuse2_demos400_steps4500_starts4_rel_aux10_auxstarts4": (
                "tiny", {**PATCHES400, "frame_film": True, "action_frame": "relative", "starts": STARTS4,
                         "arch": {**FUSE2, "cond_aux": 10.0, "cond_aux_starts": 4}}),
            # ... with each cell area-averaged to 12 x 12 pixels instead of 6 x 6 (`patch_pool = 12`: the frame read
            # at 48 x 48 instead of 24 x 24, the same 16 tokens per camera): with the choice learned (note 63), the
            # vision run presses the right button in 2 of 10 and picks nothing, where exact positions do both
            # (note 64); a cube is ~2 pixels wide at 24 x 24
            "film_patches_p12_fuse2_demos400_steps4500_starts4_rel_aux10_auxstarts4": (
                "tiny", {**PATCHES400, "patch_pool": 12, "frame_film": True, "action_frame": "relative",
                         "starts": STARTS4, "arch": {**FUSE2, "cond_aux": 10.0, "cond_aux_starts": 4}}),
            # ... film_patches_..._rel_aux10 without the FiLM of the cells: as a probe on first frames, the policy's
            # condition path chose in 91% of new layouts without it, 83% with it (note 62)
            "patches_fuse2_demos400_steps4500_starts4_rel_aux10": ("tiny", {**PATCHES400, "action_frame": "relative",
                                                                            "starts": STARTS4,
                                                                            "arch": {**FUSE2, "cond_aux": 10.0}}),
            # ... film_patches_..._rel_aux10_auxstarts4 without the FiLM (the same probe evidence)
            "patches_fuse2_demos400_steps4500_starts4_rel_aux10_auxstarts4": (
                "tiny", {**PATCHES400, "action_frame": "relative", "starts": STARTS4,
                         "arch": {**FUSE2, "cond_aux": 10.0, "cond_aux_starts": 4}}),
            # ... patches_..._auxstarts4 with twice the steps (9000, the cosine schedule over them): the `starts`
            # entry takes half of every batch, so the later samples, where execution is learned, get half the
            # privileged ceiling's 4500 x 32; with the choice learned (notes 63, 65) the failures are execution
            # (note 67: over the named button at < 2 cm and not pressing, a grasped cube carried nowhere)
            "patches_fuse2_demos400_steps9000_starts4_rel_aux10_auxstarts4": (
                "tiny", {**PATCHES400, "steps": 9000, "action_frame": "relative", "starts": STARTS4,
                         "arch": {**FUSE2, "cond_aux": 10.0, "cond_aux_starts": 4}}),
            # ... patches_..._auxstarts4 with the actions of each episode's last 3 control steps out of the chunks
            # (`action_trim_end = 3`): the recorder logs 3 steps after success, where the expert already leaves (a
            # press's last two actions go back up to 6-10 cm). From the press's bottom the chunks say "down to 4 cm,
            # then up", from states that look the same before and after the press; the privileged ceiling tells them
            # apart by the button's joint, a vision policy by a 7 mm travel of the cap (note 67)
            "patches_fuse2_demos400_steps4500_starts4_rel_aux10_auxstarts4_trim3": (
                "tiny", {**PATCHES400, "action_frame": "relative", "starts": STARTS4, "action_trim_end": 3,
                         "arch": {**FUSE2, "cond_aux": 10.0, "cond_aux_starts": 4}}),
            # ... patches_..._trim3 with twice the steps (9000): the two changes that each helped, together (9000
            # steps took the closed-loop choice from 71% to 84%, the trim took the press from 1 to 10 of 10; note 71)
            "patches_fuse2_demos400_steps9000_starts4_rel_aux10_auxstarts4_trim3": (
                "tiny", {**PATCHES400, "steps": 9000, "action_frame": "relative", "starts": STARTS4,
                         "action_trim_end": 3, "arch": {**FUSE2, "cond_aux": 10.0, "cond_aux_starts": 4}}),
            # ... patches_..._trim3 with the regression's first 4 steps counted from every change of the gripper
            # command too (`cond_aux_events`): after a grasp, where to carry the cube is a second choice (note 67),
            # made in the steps after the gripper closes, which `cond_aux_starts = 4` alone does not regress
            "patches_fuse2_demos400_steps4500_starts4_rel_aux10_auxstarts4_trim3_events": (
                "tiny", {**PATCHES400, "action_frame": "relative", "starts": STARTS4, "action_trim_end": 3,
                         "cond_aux_events": True, "arch": {**FUSE2, "cond_aux": 10.0, "cond_aux_starts": 4}}),
            # ... patches_..._trim3 with the regression weighted by each sample's keyframe weight squared
            # (`cond_aux_keyframes = 2`) in place of the first 4 steps only: the pick tasks' samples after the grasp
            # are 1.5-3.5x the mean keyframe weight (where the carried cube goes, a second choice), the drawers'
            # and the press's after their first steps 0.1-0.6x (note 67)
            "patches_fuse2_demos400_steps4500_starts4_rel_aux10_trim3_kf2": (
                "tiny", {**PATCHES400, "action_frame": "relative", "starts": STARTS4, "action_trim_end": 3,
                         "cond_aux_keyframes": 2.0, "arch": {**FUSE2, "cond_aux": 10.0}}),
            # ... trained on each episode's first 8 steps only (every sample a decision sample: ~96k in 3000 steps),
            # measured by its choice alone (stage `choice`): can this policy learn the choice at all, given the samples?
            "film_patches_fuse2_demos400_starts8_only": ("tiny", {**PATCHES400, "steps": 3000, "frame_film": True,
                                                                  "starts": {"steps": 8, "weight": 1.0, "only": True},
                                                                  "arch": FUSE2}),
            # ... the same without the query: what 400 layouts per task alone do to raw patches
            "patches_fuse2_demos400_steps4500": ("tiny", {**PATCHES400, "arch": FUSE2}),
            # ... fuse2_demos100_pos_steps4500 for 3x the steps again, keeping an EMA of the weights (evaluated with
            # it): does the vision policy learn the choice of object at all, given the steps?
            "fuse2_demos100_pos_steps13500_ema": ("tiny", {"demos": 100, "cond_positions": True, "steps": 13500,
                                                           "ema": 0.999, "arch": {"cond_layers": 2, "cond_width": 128}}),
            "fuse2_demos100_white": ("tiny", {"demos": 100, "arch": {"cond_layers": 2, "cond_width": 128,
                                                                   "cond_whiten": True}}),
            # stage `budget`: the issue's 30 minutes of 2 cores (~3500 steps on this machine, set by --budget-steps),
            # with an EMA of the weights so the same run is evaluated with its raw and its EMA weights
            "budget": ("tiny", {"ema": 0.999}),
            # chunks relative to the state they start from (a TCP target as an offset from the TCP): what the
            # wrist camera shows directly, instead of an absolute position to read off the side camera
            "relative": ("tiny", {"action_frame": "relative"}),
            # the condition's frames through a keypoint conv encoder trained with the head (spatial softmax,
            # random shifts), not the frozen tower's tokens; the world-model target stays the frozen `tiny` tokens
            "learned": ("tiny", {"frames": "learned"}),
            # ... with the encoder FiLM'd by the instruction (RT-1, BC-Z): the keypoints can follow the named object
            "learned_film": ("tiny", {"frames": "learned", "frame_film": True}),
            # ... with an auxiliary MSE regression of the chunk from the keypoints (robomimic's BC head), weight 1:
            # the flow loss alone left the encoder unused (held-out MSE the same with another sample's frames)
            "learned_aux": ("tiny", {"frames": "learned", "arch": {"frame_aux": 1.0}}),
            # stage `budget` with the learned frame encoder and its auxiliary head (`learned_aux`; vision only:
            # the privileged condition has no frames)
            "budget_learned": ("tiny", {"ema": 0.999, "frames": "learned", "arch": {"frame_aux": 1.0}}),
            # ... the base recipe on 4x the layouts (100 demos per task) for the whole budget
            "budget_demos100": ("tiny", {"ema": 0.999, "demos": 100}),
            # ... the learned encoder with its auxiliary head on 100 demos per task: at 25 it fitted the training
            # layouts only (note 14); 4x the layouts is the classic remedy for that
            "budget_learned100": ("tiny", {"ema": 0.999, "frames": "learned", "arch": {"frame_aux": 1.0}, "demos": 100}),
            # ... the frozen tower's frame tokens FiLM'd by the instruction (`cond_film`), 100 demos per task: the
            # vision policies reach an object, but the named one at chance (note 24); FiLM gives the colour word a
            # direct, multiplicative say over every frame token
            "budget_film100": ("tiny", {"ema": 0.999, "demos": 100, "cond_film": True}),
            # ... the action loss weighted by what the state alone leaves unexplained (`keyframe_weight`, power 1:
            # pipelines/keyframes.py): the policy continues toward whatever object it set off to (note 25), so the
            # few samples where the instruction decides get a larger share of the loss
            "budget_keyframe100": ("tiny", {"ema": 0.999, "demos": 100, "keyframe_weight": 1.0}),
            # ... the instruction's tokens dropped from 15% of the samples, evaluated plain and with classifier-free
            # guidance on the instruction (GUIDANCE, EMA weights): `binding_fuse2_cfg`'s change on vision
            "budget_cfg100": ("tiny", {"ema": 0.999, "demos": 100, "instruction_dropout": 0.15}),
            # the binding ceiling (stage `binding`'s scene tokens, privileged only) at the budget, with the EMA
            "budget_binding": ("tiny", {"ema": 0.999, "scene": "binding"}),
            # ... with `binding_fuse2`'s two self-attention layers over the condition
            "budget_binding_fuse2": ("tiny", {"ema": 0.999, "scene": "binding",
                                              "arch": {"cond_layers": 2, "cond_width": 128}}),
            # stage `binding` (privileged only): exact positions, each object's colour instead of its role, and the
            # instruction's named colours as a token: what is left to learn is which object the instruction names
            "binding": ("tiny", {"scene": "binding"}),
            # ... with the keyframe-weighted action loss (`budget_keyframe100`'s change, alone)
            "binding_keyframe": ("tiny", {"scene": "binding", "keyframe_weight": 1.0}),
            # ... on 100 demos per task (4x the choices to learn the binding from)
            "binding_demos100": ("tiny", {"scene": "binding", "demos": 100}),
            # ... with two self-attention layers over the condition (`fuse2`'s change): an object token can attend
            # to the instruction's token and match its colour there, in one layer, before the head reads either
            "binding_fuse2": ("tiny", {"scene": "binding", "arch": {"cond_layers": 2, "cond_width": 128}}),
            # ... both: is the binding, once the condition's tokens can meet, limited by the choices seen?
            "binding_fuse2_demos100": ("tiny", {"scene": "binding", "demos": 100,
                                                "arch": {"cond_layers": 2, "cond_width": 128}}),
            # ... binding_fuse2 with the instruction's token dropped from 15% of the samples, evaluated plain and with
            # classifier-free guidance on the instruction (GUIDANCE): the head's choice between the candidates is a
            # small part of its velocity, and guidance scales what the instruction changes
            "binding_fuse2_cfg": ("tiny", {"scene": "binding", "instruction_dropout": 0.15,
                                           "arch": {"cond_layers": 2, "cond_width": 128}}),
            # binding_fuse2_demos100 with the instruction as MiniLM's token states (what vision reads) in place of the
            # named colours' one-hots: the language half of the vision policy's binding, with exact objects
            "binding_text_fuse2_demos100": ("tiny", {"scene": "binding_text", "demos": 100,
                                                     "arch": {"cond_layers": 2, "cond_width": 128}}),
            # ... with the MiniLM token states ZCA-whitened by the training data's statistics (`arch.cond_whiten`):
            # the five colour words share most of their direction (cosine ~0.45), whitened they differ as much as
            # the words of the instruction do
            # ... with the instruction as its words' one-hots (vocabulary and place, `--binding-words`) in the same
            # 16 token rows: the text rung's control, between MiniLM's states and the named colours' one-hot token
            "binding_words_fuse2_demos100": ("tiny", {"scene": "binding_words", "demos": 100,
                                                      "arch": {"cond_layers": 2, "cond_width": 128}}),
            # ... for 3x the steps (cosine over 4500): is binding through a sequence of words learned slower, or not?
            "binding_words_fuse2_demos100_steps4500": ("tiny", {"scene": "binding_words", "demos": 100, "steps": 4500,
                                                                "arch": {"cond_layers": 2, "cond_width": 128}}),
            "binding_text_fuse2_demos100_white": ("tiny", {"scene": "binding_text", "demos": 100,
                                                           "arch": {"cond_layers": 2, "cond_width": 128,
                                                                    "cond_whiten": True}}),
            # the roles ceiling (no binding to learn) with the data, steps and fusion of the 400-demo vision runs:
            # the privileged ceiling of the same head that the issue's 0.8x target compares those runs with, and
            # what 16x the demos and 3x the steps do to execution (grasp precision: pick-and-place)
            "roles_fuse2_demos400_steps4500": ("tiny", {"demos": 400, "steps": 4500,
                                                        "arch": {"cond_layers": 2, "cond_width": 128}})}
BINDING_VARIANTS = ("binding", "binding_keyframe", "binding_fuse2", "binding_demos100",   # stage `binding`, in order
                    "binding_fuse2_demos100", "binding_fuse2_cfg", "binding_text_fuse2_demos100",
                    "binding_text_fuse2_demos100_white", "binding_words_fuse2_demos100",
                    "binding_words_fuse2_demos100_steps4500", "roles_fuse2_demos400_steps4500")
GUIDANCE = (2.0, 4.0)   # classifier-free guidance weights a run trained with instruction_dropout is also evaluated at
BUDGET_VARIANTS = ("budget", "budget_learned", "budget_demos100", "budget_learned100", "budget_film100",
                   "budget_keyframe100", "budget_binding", "budget_binding_fuse2", "budget_cfg100")


def frames_label(variant: str) -> str:
    """How a vision run's condition sees its frames, for the tables: frozen or learned, and its demos per task."""
    change = VARIANTS[variant][1]
    label = {"learned": "learned", "patches": "raw patches"}.get(change.get("frames", ""), "frozen")
    label += ", FiLM'd by the instruction" if change.get("cond_film") else ""
    label += ", read by the instruction's query" if change.get("cond_query") else ""
    label += ", cells FiLM'd by the instruction" if change.get("frame_film") and change.get("frames") == "patches" else ""
    label += f", cells pooled to {change['patch_pool']} x {change['patch_pool']} pixels" \
        if change.get("frames") == "patches" and change.get("patch_pool", 6) != 6 else ""
    label += f", chunk regressed from the condition x{change['arch']['cond_aux']:g}" \
        if change.get("arch", {}).get("cond_aux") else ""
    label += f" (on the first {change['arch']['cond_aux_starts']} steps" \
        + (" after the start and after each gripper change)" if change.get("cond_aux_events") else ")") \
        if change.get("arch", {}).get("cond_aux_starts") else ""
    label += f" (weighted by keyframe weight ^ {change['cond_aux_keyframes']:g})" if change.get("cond_aux_keyframes") else ""
    label += f", first {change.get('start_steps', 4)} steps x{change['start_weight']:g}" if change.get("start_weight") else ""
    label += f", instruction dropout {change['instruction_dropout']:g}" if change.get("instruction_dropout") else ""
    label += ", relative chunks" if change.get("action_frame") == "relative" else ""
    label += f", each episode's last {change['action_trim_end']} steps' actions masked" \
        if change.get("action_trim_end") else ""
    if change.get("starts"):
        st = change["starts"]
        label += (f", only the first {st['steps']} steps" if st.get("only") else
                  f", first {st['steps']} steps drawn again (weight {st['weight']:g})")
    return label + (f" ({change['demos']} demos per task)" if "demos" in change else "")


# ------------------------------------------------------------------------------------------ data

def data(out: Path) -> dict[str, Path]:
    """The robot demos and held-out demos, embedded with `tiny`, and both again with privileged scene tokens."""
    got = prepare(out, FULL, {"robot": Source("mcap", ROBOT, DEMOS, 0),
                              "robot_heldout": Source("mcap", ROBOT, 5, HELD_OUT_SEED)})
    for name in list(got):
        got[f"{name}-priv"] = privileged(got[name], out / "data" / f"{name}-priv")
    return got


def privileged(src: Path, dst: Path, binding: bool | str = False) -> Path:
    import shutil

    from dustdata.sim.dustbench.privileged import annotate

    if not (dst / "manifest.json").exists():
        shutil.rmtree(dst, ignore_errors=True)
        annotate(src, dst, binding=binding)
    return dst


def tower_data(out: Path, d: dict[str, Path], tower: str) -> dict[str, Path]:
    """The same demos embedded with another frozen tower: `mae` is fitted here by `dustdata tower fit` on the
    training demos' frames (never the held-out ones)."""
    from dustdata.embed.run import embed
    from dustdata.embed.tower import FitConfig, fit

    if tower == "tiny":
        return d
    if tower != "mae":
        raise SystemExit(f"unknown tower {tower!r} (tiny, mae)")
    folder = out / "towers" / tower
    fit(out / "data" / "robot-raw", folder, cfg=FitConfig(**TOWER_FIT))
    got = {}
    for name in ("robot", "robot_heldout"):
        emb = out / "data" / f"{name}-{tower}"
        if not (emb / "manifest.json").exists():
            embed(out / "data" / f"{name}-raw", emb, embedder=f"siglip:{folder}", workers=2)
        got[name], got[f"{name}-priv"] = emb, privileged(emb, out / "data" / f"{name}-{tower}-priv")
    return got


def episodes_of(dataset: Path) -> list[dict]:
    """Every episode of a converted DustBench dataset: task, seed, states [T, d_s], chunks [T, k, d_a]."""
    from dustdata.samples import decode_npy
    from dustdata.shards.manifest import load_manifest, read_episodes
    from dustdata.shards.rewrite import read_samples
    from dustdata.sim.dustbench.privileged import episode_source

    source = {r["uid"]: r["source"] for r in read_episodes(dataset)}
    eps: dict[str, dict] = {}
    for shard in load_manifest(dataset)["shards"]:
        for _, m in read_samples(dataset / shard["path"], lambda k, s: s in ("meta.json", "state.npy", "action.npy")):
            meta = json.loads(m["meta.json"])
            ep = eps.setdefault(meta["episode"], {"uid": meta["episode"], "states": [], "chunks": []})
            ep["states"].append(decode_npy(m["state.npy"]))
            ep["chunks"].append(decode_npy(m["action.npy"]))
    for uid, ep in eps.items():
        ep["task"], ep["seed"] = episode_source(source[uid])
        ep["states"], ep["chunks"] = np.stack(ep["states"]), np.stack(ep["chunks"])
    return list(eps.values())


# --------------------------------------------------------------------------------------- harness

class ReplayPolicy:
    """A recorded demo behind the Policy interface: at control step t it returns the chunk recorded at t,
    normalized and de-normalized as a trained policy's would be, and notes how far the live state is
    from the recorded one."""

    cameras: list[str] = []
    last_nfe = 0

    def __init__(self, episodes: list[dict], normalizer):
        self.by = {(e["task"], e["seed"]): e for e in episodes}
        self.normalizer, self.embodiments = normalizer, [ROBOT]
        self.chunk = episodes[0]["chunks"].shape[1]
        self.env, self.gap = None, 0.0

    def reset(self, seed: int) -> None:
        self.gap = 0.0

    def bind(self, env) -> None:
        self.env = env

    def act(self, images, state, instruction, *, embodiment, steps=4, q=1, mode="joint") -> np.ndarray:
        ep = self.by[(self.env.task, self.env.seed)]
        t = min(self.env.t, len(ep["chunks"]) - 1)
        self.gap = max(self.gap, float(np.max(np.abs(np.asarray(state) - ep["states"][t]))))
        _, chunk = self.normalizer.normalize(embodiment, ep["states"][t], ep["chunks"][t])
        return self.normalizer.denormalize_action(embodiment, chunk, state)


def harness(out: Path, d: dict[str, Path], episodes: int) -> dict:
    from dustdata.sim.dustbench import TASKS
    from pipelines.data import MixtureSpec
    from pipelines.evaluate import Job, Rollouts, Setting, evaluate

    path = out / "diagnose" / "harness.json"
    if path.exists():
        return json.loads(path.read_text())
    expert = evaluate("expert", tasks=list(TASKS), embodiment=ROBOT, episodes=episodes, seeds=(0,), workers=2,
                      out=out / "eval" / "expert")["settings"][0]
    eps = episodes_of(d["robot"])
    spec = MixtureSpec.from_config([{"path": str(d["robot"])}])
    policy = ReplayPolicy(eps, spec.normalizer)
    h = max(1, policy.chunk // 2)   # the evaluator's default exec horizon
    roll = Rollouts(policy, ROBOT, 96, 4, h)
    replays = []
    for i, ep in enumerate(eps):
        r = roll.run(Job(Setting("joint", 1), ep["task"], 0, i, ep["seed"], None))
        replays.append({"task": ep["task"], "seed": ep["seed"], "success": r["success"], "steps": r["steps"],
                        "recorded_steps": len(ep["states"]), "max_state_gap": policy.gap})
    result = {"exec_horizon": h, "chunk": policy.chunk,
              "expert": {t: expert["tasks"][t] for t in TASKS} | {"overall": expert["overall"]},
              "replay": {t: {"episodes": sum(r["task"] == t for r in replays),
                             "successes": sum(r["success"] for r in replays if r["task"] == t),
                             "max_state_gap": max((r["max_state_gap"] for r in replays if r["task"] == t), default=0.0)}
                         for t in TASKS},
              "replay_failures": [r for r in replays if not r["success"]]}
    save(path, result)
    return result


# --------------------------------------------------------------------------------------- ceiling

def more_demos(out: Path, demos: int) -> dict[str, Path]:
    """The demos per task beyond the first 25, embedded: `robot_more` (seeds 25..99), and past 100 per task
    `robot_more<N>` (N more, seeds 100..)."""
    if demos < 100:
        raise SystemExit(f"demos = {demos}: a variant's demos per task are 100 or more")
    srcs = {"robot_more": Source("mcap", ROBOT, 100 - DEMOS, DEMOS)}
    if demos > 100:
        srcs[f"robot_more{demos - 100}"] = Source("mcap", ROBOT, demos - 100, 100)
    return prepare(out, FULL, srcs)


def run_dir(out: Path, model: str, condition: str, seed: int, variant: str = "base") -> Path:
    return out / "runs" / f"{model}-{condition}{'' if variant == 'base' else '-' + variant}-s{seed}"


def train(out: Path, d: dict[str, Path], model: str, condition: str, seed: int, steps: int,
          variant: str = "base") -> Path:
    from pipelines.config import load
    from pipelines.train import Trainer

    run = run_dir(out, model, condition, seed, variant)
    if not (run / "summary.json").exists():
        tower, change = VARIANTS[variant]
        d = tower_data(out, d, tower)
        base = tomllib.loads(BASE.read_text())
        path = [str(d["robot-priv"] if condition == "privileged" else d["robot"])]
        # the colour-and-instruction scene tokens (section 10): the named colours, or the instruction's MiniLM tokens
        bind = {"binding": True, "binding_text": "text", "binding_words": "words"}.get(change.get("scene"), False)
        tag = {"text": "bindtext", "words": "bindwords"}.get(bind, "bind")
        change = {k: v for k, v in change.items() if k != "scene"}
        if bind:
            path = [str(privileged(d["robot"], out / "data" / f"robot-{tag}", binding=bind))]
        if "demos" in change:   # the extra demos, recorded from the seeds after the first 25
            for name, more in more_demos(out, change.pop("demos")).items():
                if condition == "privileged":
                    more = privileged(more, out / "data" / f"{name}-{tag if bind else 'priv'}", binding=bind)
                path.append(str(more))
        starts = change.pop("starts", None)   # a second entry of the same datasets drawing each episode's first steps
        if change.get("action_frame") == "relative":   # datasets prepared before stats.json had the relative frame
            for root in path:
                ensure_relative_stats(Path(root))
        cfg = load(base={**base, "out": str(run), "model": model, "init_from": "", "steps": steps, "seed": seed,
                         "data": ([] if (starts or {}).get("only") else [{"path": path}])
                                 + ([{"path": path, "starts": starts["steps"], "weight": starts["weight"]}]
                                    if starts else []),
                         "log_every": 100,
                         "condition": "privileged" if condition == "privileged" else "embedded", **change})
        print(f"\n== train {run.name}: {cfg.steps} steps", flush=True)
        t0 = time.time()
        Trainer(cfg, resume=True).fit()
        (run / "wall_s.txt").write_text(f"{time.time() - t0:.0f}\n")
        from report import cpu_model

        (run / "cpu.txt").write_text(cpu_model() + "\n")   # the machine kind the wall time is of
    return run


def wall_of(run: Path) -> str:
    """A run's training wall time in seconds and the CPU it ran on (the AMD EPYC kind trains ~3x slower)."""
    if not (run / "wall_s.txt").exists():
        return ""
    cpu = (run / "cpu.txt").read_text().strip() if (run / "cpu.txt").exists() else ""
    kind = "AMD EPYC" if "EPYC" in cpu else "Intel Xeon" if "Xeon" in cpu else cpu
    return (run / "wall_s.txt").read_text().strip() + (f" ({kind})" if kind else "")


def closed_loop(out: Path, run: Path, episodes: int, exec_horizon: int | None = None, weights: str = "auto",
                ensemble: float | None = None, noise: str = "fresh", guidance: float = 1.0) -> dict:
    """The run on the evaluation seeds; exec_horizon None is the evaluator's default (k // 2, or 1 with
    `ensemble`); weights as `dustdata eval --weights` (auto: the EMA when the run kept one); ensemble and
    guidance as `dustdata eval --ensemble` and `--guidance`."""
    from dustdata.sim.dustbench import TASKS
    from pipelines.evaluate import evaluate

    res = (out / "eval" / run.name / ("" if exec_horizon is None else f"h{exec_horizon}")
           / ("" if ensemble is None else f"e{ensemble:g}") / ("" if noise == "fresh" else f"noise-{noise}")
           / ("" if weights == "auto" else weights) / ("" if guidance == 1 else f"g{guidance:g}") / "results.json")
    if not res.exists():
        print(f"\n== eval {run.name} exec horizon {exec_horizon or 'default'} weights {weights} ensemble {ensemble} "
              f"noise {noise} guidance {guidance:g}", flush=True)
        evaluate(run, tasks=list(TASKS), embodiment=ROBOT, episodes=episodes, seeds=(0,), workers=2, out=res.parent,
                 exec_horizon=exec_horizon, weights=weights, ensemble=ensemble, noise=noise, guidance=guidance)
    return json.loads(res.read_text())["settings"][0]


# ------------------------------------------------------------------------------------- precision

class Perturbed:
    """A privileged policy whose scene tokens carry a perception error: every object's x and y offset by
    N(0, sigma) for the whole episode (drawn from the episode's seed), as a readout that misplaces each object
    of a new layout would. The policy's interface otherwise unchanged."""

    def __init__(self, policy, sigma_cm: float):
        from dustdata.sim.dustbench.privileged import FEATURES, MAX_OBJECTS

        self.max_objects = MAX_OBJECTS
        self.policy, self.sigma_dm = policy, sigma_cm / 10.0   # the tokens' positions are in dm
        self.xy, self.valid = [FEATURES.index("x_dm"), FEATURES.index("y_dm")], FEATURES.index("valid")
        self.offsets = None

    def __getattr__(self, name):
        return getattr(self.policy, name)

    def reset(self, seed: int) -> None:
        self.policy.reset(seed)
        self.offsets = np.random.default_rng([int(seed), 7]).normal(0.0, self.sigma_dm, (self.max_objects, 2))

    def act(self, images, state, instruction, *, scene, **kw):
        scene = np.array(scene, np.float32, copy=True)
        scene[:, self.xy] += self.offsets[:len(scene)] * scene[:, [self.valid]]   # padding tokens stay zero
        return self.policy.act(images, state, instruction, scene=scene, **kw)


def precision(out: Path, d: dict[str, Path], run: Path, episodes: int) -> None:
    """Stage `precision`: the privileged `dust` run evaluated with its object positions perturbed (PRECISION_CM),
    and the layouts' spread, which turns an error into the R^2 a readout with that error would score."""
    from dustdata.sim.dustbench import TASKS
    from pipelines.evaluate import evaluate, load_policy, resolve

    spread = out / "diagnose" / "layout_spread.json"
    if not spread.exists():
        t = probe_table(d["robot-priv"], 4)
        first = np.array([i for i in range(len(t["episode"])) if i == 0 or t["episode"][i] != t["episode"][i - 1]])
        xy = np.concatenate([targets(t["priv"][first][t["task"][first] == k])["target"] for k in TASKS])
        save(spread, {"named_object_std_cm": (10 * xy.std(0)).round(2).tolist(), "episodes": len(first)})
    for sigma in PRECISION_CM:
        res = out / "eval" / run.name / f"precision-{sigma:g}cm" / "results.json"
        if not res.exists():
            print(f"\n== eval {run.name} with positions off by N(0, {sigma} cm)", flush=True)
            spec, _ = resolve(run)
            evaluate(Perturbed(load_policy(spec), sigma), tasks=list(TASKS), embodiment=ROBOT, episodes=episodes,
                     seeds=(0,), workers=1, out=res.parent)


# ---------------------------------------------------------------------------------------- probes

def patch_tokens(jpeg: bytes, grid: int) -> np.ndarray:
    """A frame as `frames = "patches"` gives it to the head, less the Linear: grid x grid cells, each area-averaged
    to PATCH_PIXELS // grid pixels per side (6 x 6 at grid 4, 3 x 3 at grid 8 on 96 x 96), RGB in [-1, 1]
    -> float32 [grid^2, 3 p^2]."""
    from dustdata.samples import decode_jpeg

    img = decode_jpeg(jpeg).astype(np.float32) / 127.5 - 1.0
    s, p = img.shape[0], PATCH_PIXELS // grid
    f = s // (grid * p)
    img = img.reshape(grid * p, f, grid * p, f, 3).mean(axis=(1, 3))
    return img.reshape(grid, p, grid, p, 3).transpose(0, 2, 1, 3, 4).reshape(grid * grid, -1)


def probe_table(dataset: Path, grid: int, pixels: bool = False) -> dict:
    """Per sample: features (frame tokens of side + wrist at `grid`, the instruction's sentence vector),
    the privileged tokens, the task and the episode. With `pixels` the tokens are the frames' raw cells
    (`patch_tokens`) instead of the frozen tower's."""
    from safetensors.numpy import load_file

    from dustdata.samples import decode_npy
    from dustdata.shards.manifest import load_manifest
    from dustdata.shards.rewrite import read_samples
    from pipelines.condition import pool_grid

    m = load_manifest(dataset)
    table = load_file(dataset / m["embedder"]["instructions"]["path"])["sentence"]
    index = json.loads((dataset / m["embedder"]["instructions"]["index"]).read_text())
    want = {"side.emb.npy", "wrist.emb.npy", "privileged.npy", "instruction.txt", "meta.json", "state.npy"}
    if pixels:
        want = (want - {"side.emb.npy", "wrist.emb.npy"}) | {"side.jpg", "wrist.jpg"}
    feats, priv, tasks, eps, states, toks, sents = [], [], [], [], [], [], []
    for shard in m["shards"]:
        for _, s in read_samples(dataset / shard["path"], lambda k, x: x in want):
            frames = [patch_tokens(s[f"{c}.jpg"], grid) if pixels else
                      pool_grid(decode_npy(s[f"{c}.emb.npy"]).astype(np.float32), grid) for c in ("side", "wrist")]
            sents.append(table[index[s["instruction.txt"].decode()]])
            toks.append(np.concatenate(frames))
            feats.append(np.concatenate([*(f.ravel() for f in frames), sents[-1]]))
            priv.append(decode_npy(s["privileged.npy"]).astype(np.float32))
            states.append(decode_npy(s["state.npy"]))
            meta = json.loads(s["meta.json"])
            eps.append(meta["episode"])
            tasks.append(meta["episode"].rsplit("_", 2)[0])
    return {"x": np.stack(feats), "priv": np.stack(priv), "task": np.array(tasks), "episode": np.array(eps),
            "state": np.stack(states), "tokens": np.stack(toks), "sentence": np.stack(sents)}


def targets(priv: np.ndarray) -> dict[str, np.ndarray]:
    """objects: every object's xy [n, 2 n_obj]; target: the named object's xy [n, 2]; identity: one-hot of
    the named object among the objects of its kind [n, n_kind] (chance 1 / n_kind)."""
    from dustdata.sim.dustbench.privileged import FEATURES

    col = {f: i for i, f in enumerate(FEATURES)}
    valid = priv[0, :, col["valid"]] > 0.5          # the same slots are real for every sample of one task
    xy = priv[:, valid][:, :, [col["x_dm"], col["y_dm"]]]
    role = priv[:, valid, col["role:target"]]
    kind = priv[0, valid][:, [i for f, i in col.items() if f.startswith("kind:")]].argmax(1)
    target_slot = role.argmax(1)
    same = kind == kind[target_slot[0]]
    n = len(priv)
    return {"objects": xy.reshape(n, -1), "target": xy[np.arange(n), target_slot],
            "identity": np.eye(valid.sum())[target_slot][:, same]}


def standardize(x_tr: np.ndarray, x_te: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    keep = x_tr.std(0) > 1e-6
    mu, sd = x_tr[:, keep].mean(0), x_tr[:, keep].std(0)
    return (x_tr[:, keep] - mu) / sd, (x_te[:, keep] - mu) / sd


def ridge(x_tr, y_tr, x_te, ep_tr) -> np.ndarray:
    """Dual-form ridge; lambda chosen on a held-out fifth of the training episodes, then refitted."""
    names = np.unique(ep_tr)
    val = np.isin(ep_tr, np.random.default_rng(0).choice(names, max(1, len(names) // 5), replace=False))

    def fit(a, b, c, lam):
        a1, c1 = np.hstack([a, np.ones((len(a), 1))]), np.hstack([c, np.ones((len(c), 1))])
        return c1 @ (a1.T @ np.linalg.solve(a1 @ a1.T + lam * np.eye(len(a1)), b - b.mean(0))) + b.mean(0)

    scores = [(float(((fit(x_tr[~val], y_tr[~val], x_tr[val], lam) - y_tr[val]) ** 2).mean()), lam) for lam in LAMBDAS]
    return fit(x_tr, y_tr, x_te, min(scores)[1])


def mlp(x_tr, y_tr, x_te, seed: int = 0, epochs: int = 400) -> np.ndarray:
    """PCA to 256 dims (fitted on train), then a 2-layer MLP (256 hidden, dropout, weight decay), full batch."""
    import torch

    u, s, vt = np.linalg.svd(x_tr - x_tr.mean(0), full_matrices=False)
    comps = vt[:256]
    p_tr, p_te = (x_tr - x_tr.mean(0)) @ comps.T, (x_te - x_tr.mean(0)) @ comps.T
    sd = p_tr.std(0) + 1e-6
    mu_y, sd_y = y_tr.mean(0), y_tr.std(0) + 1e-6
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(p_tr.shape[1], 256), torch.nn.GELU(), torch.nn.Dropout(0.2),
                              torch.nn.Linear(256, y_tr.shape[1]))
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=0.05)
    a = torch.tensor(p_tr / sd, dtype=torch.float32)
    b = torch.tensor((y_tr - mu_y) / sd_y, dtype=torch.float32)
    for _ in range(epochs):
        opt.zero_grad()
        torch.nn.functional.mse_loss(net(a), b).backward()
        opt.step()
    net.eval()
    with torch.no_grad():
        return net(torch.tensor(p_te / sd, dtype=torch.float32)).numpy() * sd_y + mu_y


def r2(pred: np.ndarray, y: np.ndarray) -> float:
    """Mean over output columns of 1 - SSE / SST (held-out variance)."""
    return float(np.mean(1 - ((pred - y) ** 2).sum(0) / ((y - y.mean(0)) ** 2).sum(0).clip(1e-12)))


def probes(out: Path, d: dict[str, Path], tower: str = "tiny") -> dict:
    """Fitted on the training demos (25 layouts per task), scored on the held-out demos (5 per task):
    over all tasks, the gripper's xyz (it moves within an episode: what the tokens say of where things
    are) and the named object's xy (where the instruction's object is: localization and binding of the
    colour word); per task, the named object's identity among the objects of its kind."""
    from dustdata.sim.dustbench import TASKS

    path = out / "diagnose" / f"probes-{tower}.json"
    if path.exists():
        return json.loads(path.read_text())
    d = tower_data(out, d, tower)
    result: dict = {"tower": tower, "grids": {}}
    for grid in GRIDS:
        tr, te = probe_table(d["robot-priv"], grid), probe_table(d["robot_heldout-priv"], grid)
        x_tr, x_te = standardize(tr["x"], te["x"])
        fits = {"ridge": lambda x, y, xt, ep: ridge(x, y, xt, ep), "mlp": lambda x, y, xt, ep: mlp(x, y, xt)}
        rows: dict = {"train": len(x_tr), "test": len(x_te), "features": x_tr.shape[1]}
        target_tr = np.concatenate([targets(tr["priv"][tr["task"] == t])["target"] for t in TASKS])
        target_te = np.concatenate([targets(te["priv"][te["task"] == t])["target"] for t in TASKS])
        order_tr = np.concatenate([np.flatnonzero(tr["task"] == t) for t in TASKS])
        order_te = np.concatenate([np.flatnonzero(te["task"] == t) for t in TASKS])
        for name, fn in fits.items():
            ee = fn(x_tr, tr["state"][:, :3], x_te, tr["episode"])
            rows[f"{name}_ee_r2"] = [round(r2(ee[:, [i]], te["state"][:, [i]]), 3) for i in range(3)]
            tgt = fn(x_tr[order_tr], target_tr, x_te[order_te], tr["episode"][order_tr])
            rows[f"{name}_target_r2"] = [round(r2(tgt[:, [i]], target_te[:, [i]]), 3) for i in range(2)]
        per_task = {}
        for task in TASKS:
            a, b = tr["task"] == task, te["task"] == task
            xa, xb = standardize(tr["x"][a], te["x"][b])
            ya, yb = targets(tr["priv"][a])["identity"], targets(te["priv"][b])["identity"]
            per_task[task] = {"chance": round(1 / yb.shape[1], 3)}
            for name, fn in fits.items():
                pred = fn(xa, ya, xb, tr["episode"][a])
                per_task[task][name] = round(float((pred.argmax(1) == yb.argmax(1)).mean()), 3)
        rows["identity"] = per_task
        print(f"probe {tower} grid {grid}: {rows}", flush=True)
        result["grids"][str(grid)] = rows
    save(path, result)
    return result


def set_probe(tok_tr, sent_tr, y_tr, tok_te, sent_te, grid: int, positions: bool, seed: int = 0) -> np.ndarray:
    """The policy's view of the frames: the frame tokens as an unordered set (standardized, each with its camera's
    one-hot and, with `positions`, its cell's 2-D sin-cos position, as `cond_positions` gives the head), read by
    one cross-attention layer whose query is the instruction's sentence vector, then an MLP of the readout and
    the sentence. Minibatch AdamW, SET_PROBE's settings; the targets standardized."""
    import torch
    from torch import nn

    from dust_model.blocks import POS_FEATURES, sincos_2d

    cfg = SET_PROBE
    n_tok = tok_tr.shape[1]
    cams = n_tok // (grid * grid)
    mu, sd = tok_tr.reshape(-1, tok_tr.shape[-1]).mean(0), tok_tr.reshape(-1, tok_tr.shape[-1]).std(0) + 1e-6
    extra = [np.repeat(np.eye(cams, dtype=np.float32), grid * grid, 0)]
    if positions:
        extra.append(np.tile(sincos_2d(grid, POS_FEATURES).numpy(), (cams, 1)))
    extra = np.concatenate(extra, 1)

    def tokens(t):
        return torch.tensor(np.concatenate([(t - mu) / sd, np.broadcast_to(extra, (len(t), *extra.shape))], -1),
                            dtype=torch.float32)

    mu_y, sd_y = y_tr.mean(0), y_tr.std(0) + 1e-6
    torch.manual_seed(seed)

    class Probe(nn.Module):
        def __init__(self):
            super().__init__()
            w = cfg["width"]
            self.tok = nn.Linear(tok_tr.shape[-1] + extra.shape[1], w)
            self.query = nn.Linear(sent_tr.shape[-1], w)
            self.attn = nn.MultiheadAttention(w, cfg["heads"], batch_first=True)
            self.head = nn.Sequential(nn.Linear(w + sent_tr.shape[-1], 128), nn.GELU(), nn.Linear(128, y_tr.shape[1]))

        def forward(self, t, q):
            k = self.tok(t)
            read = self.attn(self.query(q)[:, None], k, k, need_weights=False)[0][:, 0]
            return self.head(torch.cat([read, q], -1))

    net = Probe()
    opt = torch.optim.AdamW(net.parameters(), lr=cfg["lr"], weight_decay=0.05)
    t_tr, q_tr = tokens(tok_tr), torch.tensor(sent_tr, dtype=torch.float32)
    b_tr = torch.tensor((y_tr - mu_y) / sd_y, dtype=torch.float32)
    g = torch.Generator().manual_seed(seed)
    for _ in range(cfg["epochs"]):
        for idx in torch.randperm(len(t_tr), generator=g).split(cfg["batch"]):
            opt.zero_grad()
            nn.functional.mse_loss(net(t_tr[idx], q_tr[idx]), b_tr[idx]).backward()
            opt.step()
    net.eval()
    with torch.no_grad():
        return net(tokens(tok_te), torch.tensor(sent_te, dtype=torch.float32)).numpy() * sd_y + mu_y


def set_probes(out: Path, d: dict[str, Path], tower: str = "tiny") -> dict:
    """`set_probe` without and with positions, on the same split as `probes`: the gripper's xyz and the named
    object's xy, held-out R^2, at each grid."""
    from dustdata.sim.dustbench import TASKS

    path = out / "diagnose" / f"setprobe-{tower}.json"
    if path.exists():
        return json.loads(path.read_text())
    pixels = tower == "patches"   # the raw frames' cells, as `frames = "patches"` gives them to the head
    d = d if pixels else tower_data(out, d, tower)
    result: dict = {"tower": tower, "settings": SET_PROBE, "grids": {}}
    for grid in GRIDS:
        tr, te = probe_table(d["robot-priv"], grid, pixels), probe_table(d["robot_heldout-priv"], grid, pixels)
        target_tr = np.concatenate([targets(tr["priv"][tr["task"] == t])["target"] for t in TASKS])
        target_te = np.concatenate([targets(te["priv"][te["task"] == t])["target"] for t in TASKS])
        order_tr = np.concatenate([np.flatnonzero(tr["task"] == t) for t in TASKS])
        order_te = np.concatenate([np.flatnonzero(te["task"] == t) for t in TASKS])
        rows: dict = {}
        for positions in (False, True):
            name = "positions" if positions else "set"
            ee = set_probe(tr["tokens"], tr["sentence"], tr["state"][:, :3], te["tokens"], te["sentence"], grid,
                           positions)
            rows[f"{name}_ee_r2"] = [round(r2(ee[:, [i]], te["state"][:, [i]]), 3) for i in range(3)]
            tgt = set_probe(tr["tokens"][order_tr], tr["sentence"][order_tr], target_tr, te["tokens"][order_te],
                            te["sentence"][order_te], grid, positions)
            rows[f"{name}_target_r2"] = [round(r2(tgt[:, [i]], target_te[:, [i]]), 3) for i in range(2)]
            print(f"set probe {tower} grid {grid} {name}: {rows}", flush=True)
        result["grids"][str(grid)] = rows
    save(path, result)
    return result


# -------------------------------------------------------------------------------------- open loop

def open_loop(out: Path, run: Path, held_out: Path, batches: int = 30) -> float:
    """Mean squared error of 4-step sampled chunks vs the recorded ones on held-out demos (normalized); beside it
    (`mse_rolled`) the same with every sample's frames (its frame tokens, or its pixels for a learned encoder;
    for a privileged run its whole scene) taken from the next sample of the batch: how much the policy reads them."""
    from pipelines import checkpoint

    path = out / "diagnose" / f"openloop-{run.name}.json"
    if path.exists() and "mse_rolled" in json.loads(path.read_text()):
        return json.loads(path.read_text())["mse"]
    sums = {"mse": [0.0, 0], "mse_rolled": [0.0, 0]}
    for _, got in zip(range(batches), chunk_errors(run, held_out, seed=3)):
        for name, err in (("mse", got["own"]), ("mse_rolled", got["other"])):
            sums[name][0] += float(err.sum())
            sums[name][1] += int(got["values"].sum())
    got = {k: v[0] / v[1] for k, v in sums.items()}
    save(path, {"run": str(run), "held_out": str(held_out), "checkpoint": str(checkpoint.resolve(run)),
                **got, "values": sums["mse"][1]})
    return got["mse"]


# ----------------------------------------------------------------------------------------- report

def save(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=1) + "\n")
    tmp.replace(path)


def pct(entry: dict) -> str:
    lo, hi = entry["ci95"]
    return f"{100 * entry['rate']:.0f} [{100 * lo:.0f}, {100 * hi:.0f}]"


BENCH = REPO / "bench"   # where the kept result files and DIAGNOSIS.md go: this checkout's, or --report-to's
KEPT = BENCH / "diagnosis"   # the small result files of every finished piece, committed (see keep)
EARLIER = BENCH / "diagnosis_earlier.md"


def keep(out: Path) -> None:
    """Copy the small result files under OUT (probe and harness tables, evaluations, run summaries, losses and
    wall times) into bench/diagnosis/, the same layout: the report is written from there, so that it survives
    OUT (a cache of datasets and checkpoints that a fresh machine does not have)."""
    import shutil

    wanted = [*out.glob("diagnose/*.json"), *out.glob("eval/**/results.json"), *out.glob("eval/**/which.json"),
              *out.glob("eval/**/heading.json"),
              *(f for name in ("summary.json", "wall_s.txt", "cpu.txt") for f in out.glob(f"runs/*/{name}"))]
    for f in wanted:
        dst = KEPT / f.relative_to(out)
        if not dst.exists() or dst.read_bytes() != f.read_bytes():
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(f, dst)
    for f in out.glob("runs/*/summary.json"):   # a finished run's training loss, not its per-step log (~1 MB)
        save(KEPT / f.parent.relative_to(out) / "train_loss.json", {"loss_action_last20": train_loss(f.parent)})


def report(out: Path, args, seeds: list[int]) -> str:
    """DIAGNOSIS.md: the tables of runs whose result files were not kept (bench/diagnosis_earlier.md, verbatim),
    then those from bench/diagnosis/ (after keeping what OUT has), then the notes."""
    from dustdata.sim.dustbench import CATEGORIES, TASKS
    from report import cpu_model

    keep(out)
    out = KEPT
    diag = out / "diagnose"
    lines = ["# DustBench diagnosis", "",
             f"Written by `bench/diagnose.py` ({time.strftime('%Y-%m-%d %H:%M')}, report written on {cpu_model()}; each wall time names the CPU it ran on). Data: 25 expert "
             "demos per task (seeds 0..24, the reproduction's, and the demo's until note 72), 5 held-out demos per task (seeds "
             f"30000..). Training: preset `small`, batch 32, lr 3e-4, {args.steps} steps, from scratch; evaluation: "
             f"seed set 0, {args.episodes} episodes per task, N_A = 4, exec horizon k/2. Success % [95% Wilson].", ""]
    if EARLIER.exists():
        lines += [EARLIER.read_text().rstrip(), ""]
    h = json.loads((diag / "harness.json").read_text()) if (diag / "harness.json").exists() else None
    if h:
        lines += ["## 1. The harness", "",
                  f"The scripted expert closed-loop on the evaluation seeds, and every recorded demo replayed through "
                  f"the evaluator's rollout loop as chunks of {h['chunk']} (normalized, de-normalized, gripper "
                  f"binarized), {h['exec_horizon']} executed per plan.", "",
                  "| task | expert, eval seeds | demos replayed: successes | largest state gap (m) |", "|---|---|---|---|"]
        for t in TASKS:
            r = h["replay"][t]
            lines.append(f"| {t} | {pct(h['expert'][t])} | {r['successes']} / {r['episodes']} | {r['max_state_gap']:.1e} |")
        n = sum(r["episodes"] for r in h["replay"].values())
        s = sum(r["successes"] for r in h["replay"].values())
        lines += [f"| all | {pct(h['expert']['overall'])} | {s} / {n} | |", ""]
    evals = {}
    for model in MODELS:
        for cond in CONDITIONS:
            for seed in seeds:
                res = out / "eval" / run_dir(out, model, cond, seed).name / "results.json"
                if res.exists():
                    evals[(model, cond, seed)] = json.loads(res.read_text())["settings"][0]
    if evals:
        cats = [c for c in CATEGORIES]
        lines += ["## 2. Privileged ceiling vs the vision policy", "",
                  "vision: frozen `tiny` tower tokens (side, wrist; grid 4) + MiniLM instruction tokens, as the "
                  "reproduction; privileged: the object tokens of dustdata/sim/dustbench/privileged.py (no frames, no "
                  "text). Same heads, data, steps and evaluation seeds.", "",
                  "| model | condition | seed | " + " | ".join(TASKS) + " | " + " | ".join(cats) + " | overall | "
                  "train action loss (last 20%) | held-out action MSE |", "|" + "---|" * (len(TASKS) + len(cats) + 6)]
        for (model, cond, seed), row in sorted(evals.items()):
            run = run_dir(out, model, cond, seed)
            ol = diag / f"openloop-{run.name}.json"
            olj = json.loads(ol.read_text()) if ol.exists() else {}
            mse = f"{olj['mse']:.4f}" if olj else ""
            rolled = f"{olj['mse_rolled']:.4f}" if "mse_rolled" in olj else ""
            lines.append(f"| {model} | {cond} | {seed} | " + " | ".join(pct(row["tasks"][t]) for t in TASKS) + " | "
                         + " | ".join(pct(row["categories"][c]) for c in cats) + f" | {pct(row['overall'])} | "
                         f"{train_loss(run):.4f} | {mse} |")
        lines.append("")
        for model in MODELS:
            for seed in seeds:
                v, p = evals.get((model, "vision", seed)), evals.get((model, "privileged", seed))
                if v and p and p["overall"]["rate"] > 0:
                    lines.append(f"- {model}, seed {seed}: vision / privileged overall success = "
                                 f"{v['overall']['rate'] / p['overall']['rate']:.2f} (target >= 0.8)")
        lines.append("")
    probe_files = sorted(diag.glob("probes-*.json"))
    if probe_files:
        from dustdata.sim.dustbench import TASKS as ALL
        lines += ["## 3. What the frozen features hold", "",
                  "Probes from the side + wrist frame tokens (pooled to the grid) and the instruction's sentence vector, "
                  "fitted on the 150 training demos and scored on the 30 held-out demos (other layouts): held-out R^2 "
                  "of the gripper's x, y, z and of the named object's x, y (all tasks), and accuracy of the named "
                  "object's identity among the objects of its kind (per task; push_zone always names block 0, so "
                  "its identity is trivial). Ridge: dual form, lambda chosen on held-out training episodes; MLP: "
                  "PCA 256 + one hidden layer of 256.", "",
                  "| tower | grid | probe | gripper x | y | z | named object x | y | " + " | ".join(
                      f"identity {t} (chance)" for t in ALL) + " |", "|" + "---|" * (8 + len(ALL))]
        for f in probe_files:
            pr = json.loads(f.read_text())
            for grid, r in pr["grids"].items():
                for name in ("ridge", "mlp"):
                    ident = " | ".join(f"{r['identity'][t][name]:.2f} ({r['identity'][t]['chance']:.2f})" for t in ALL)
                    lines.append(f"| {pr['tower']} | {grid} | {name} | " + " | ".join(f"{v:.2f}" for v in r[f"{name}_ee_r2"])
                                 + " | " + " | ".join(f"{v:.2f}" for v in r[f"{name}_target_r2"]) + f" | {ident} |")
        lines.append("")
    set_files = sorted(diag.glob("setprobe-*.json"))
    if set_files:
        if not probe_files:   # the ridge and MLP tables are the earlier tables' (section 3 there)
            lines += ["## 3. What the frozen features hold (the policy's view)", "",
                      "The ridge and MLP probes are the earlier tables' section 3 (their result file was lost with "
                      "its machine); they read the flattened tokens, so each token's place is known to them.", ""]
        lines += [("Beside them, t" if probe_files else "Here t") + "he frame tokens as the policy's head reads them: "
                  "an unordered set (each token "
                  "standardized, with its camera's one-hot), read by one cross-attention layer whose query is the "
                  "instruction's sentence vector, then an MLP; `set` without, `positions` with each token's grid "
                  "cell as 2-D sin-cos features (what `cond_positions` adds). Same split and targets; minibatch "
                  "AdamW " + ", ".join(f"{k} {v}" for k, v in SET_PROBE.items()) + ". Tower `patches`: no tower, the "
                  f"frames' raw cells, each area-averaged to {PATCH_PIXELS} / grid pixels per side (what "
                  "`frames = \"patches\"` gives the head, before its Linear).", "",
                  "| tower | grid | probe | gripper x | y | z | named object x | y |", "|---|---|---|---|---|---|---|---|"]
        for f in set_files:
            sp = json.loads(f.read_text())
            for grid, r in sp["grids"].items():
                for name in ("set", "positions"):
                    lines.append(f"| {sp['tower']} | {grid} | {name} | " + " | ".join(
                        f"{v:.2f}" for v in r[f"{name}_ee_r2"] + r[f"{name}_target_r2"]) + " |")
        lines.append("")
    changes = {v: json.loads(res.read_text())["settings"][0] for v in VARIANTS
               if (res := out / "eval" / run_dir(out, "dust", "vision", 0, v).name / "results.json").exists()}
    if changes:
        base = changes["base"]["overall"]["rate"] if "base" in changes else None
        lines += ["## 4. Changes, each alone (`dust`, vision condition, seed 0)", "",
                  "Held-out action MSE beside the same with each sample's frames taken from another sample "
                  "(`rolled`): equal MSEs mean the policy does not read its frames."
                  + ("" if base is not None else " The base's run is the earlier tables' (its folder was lost), so "
                     "`vs base` is left blank here."), "",
                  "| change | tower | config | " + " | ".join(CATEGORIES) + " | overall | vs base (points) | "
                  "held-out action MSE | rolled | train wall (s) |", "|---|---|---|" + "---|" * (len(CATEGORIES) + 5)]
        for v, row in changes.items():
            run = run_dir(out, "dust", "vision", 0, v)
            ol = diag / f"openloop-{run.name}.json"
            olj = json.loads(ol.read_text()) if ol.exists() else {}
            mse = f"{olj['mse']:.4f}" if olj else ""
            rolled = f"{olj['mse_rolled']:.4f}" if "mse_rolled" in olj else ""
            wall = wall_of(run)
            vs = "" if base is None else f"{100 * (row['overall']['rate'] - base):+.0f}"
            tower, change = VARIANTS[v]
            lines.append(f"| {v} | {tower} | {json.dumps(change) if change else '(reproduction)'} | "
                         + " | ".join(pct(row["categories"][c]) for c in CATEGORIES) + f" | {pct(row['overall'])} | "
                         f"{vs} | {mse} | {rolled} | {wall} |")
        lines.append("")
        # the issue's 0.8x target: each 400-demo run against the privileged ceiling of the same head, data and fusion
        # at 4500 steps (section 10's roles row; the line names it)
        ref = out / "eval" / run_dir(out, "dust", "privileged", 0, "roles_fuse2_demos400_steps4500").name / "results.json"
        if ref.exists():
            ceiling = json.loads(ref.read_text())["settings"][0]["overall"]["rate"]
            for v, row in changes.items():
                if VARIANTS[v][1].get("demos") == 400 and ceiling > 0:
                    lines.append(f"- {v}: vision / privileged (roles_fuse2_demos400_steps4500, "
                                 f"{100 * ceiling:.0f}%) overall success = {row['overall']['rate'] / ceiling:.2f} "
                                 "(target >= 0.8)")
            lines.append("")
    hz = {(cond, h): json.loads(res.read_text())["settings"][0] for cond in CONDITIONS for h in HORIZONS
          if (res := out / "eval" / run_dir(out, "dust", cond, 0).name / f"h{h}" / "results.json").exists()}
    if hz:
        lines += ["## 5. Exec horizon (eval only, the same `dust` runs, seed 0)", "",
                  "| condition | exec horizon | " + " | ".join(CATEGORIES) + " | overall | act calls |",
                  "|---|---|" + "---|" * (len(CATEGORIES) + 2)]
        for cond in CONDITIONS:
            rows = [(4, evals.get(("dust", cond, 0)))] + [(h, hz.get((cond, h))) for h in HORIZONS]
            for h, row in sorted((h, r) for h, r in rows if r):
                lines.append(f"| {cond} | {h} | " + " | ".join(pct(row["categories"][c]) for c in CATEGORIES)
                             + f" | {pct(row['overall'])} | {row['act_calls']} |")
        lines.append("")
    budget = {(m, c, v, w): (run, json.loads(res.read_text())["settings"][0]) for v in BUDGET_VARIANTS
              for m in MODELS for c in CONDITIONS for w in ("raw", "ema", *(f"ema/g{g:g}" for g in GUIDANCE))
              if (res := out / "eval" / (run := run_dir(out, m, c, 0, v)).name / w / "results.json").exists()}
    if budget:
        lines += ["## 6. The 30-minute budget (seed 0)", "",
                  "The same recipe as section 2 trained for the steps that fit the issue's 30 minutes of these "
                  "2 cores (the `steps` column: fewer where a step costs more), cosine over the real step count, "
                  "keeping an EMA of the weights (decay 0.999, with the trainer's "
                  "warm-up); one run "
                  "each, evaluated with its raw and with its EMA weights. frames: the condition's frame tokens, "
                  "`frozen` (the `tiny` tower's) or `learned` (the keypoint encoder trained with the head, "
                  "`frames = \"learned\"`).", "",
                  "| model | condition | frames | steps | weights | " + " | ".join(TASKS) + " | " + " | ".join(CATEGORIES)
                  + " | overall | train action loss (last 20%) | train wall (s) |",
                  "|---|---|---|---|---|" + "---|" * (len(TASKS) + len(CATEGORIES) + 3)]
        for (m, c, v, w), (run, row) in budget.items():
            wall = wall_of(run)
            frames = ("binding: colours + the instruction's colours" if "binding" in v else "roles") \
                if c == "privileged" else frames_label(v)
            steps = json.loads((run / "summary.json").read_text())["steps"]
            weights = w.replace("/g", ", guidance ")
            lines.append(f"| {m} | {c} | {frames} | {steps} | {weights} | " + " | ".join(pct(row["tasks"][t]) for t in TASKS) + " | "
                         + " | ".join(pct(row["categories"][x]) for x in CATEGORIES) + f" | {pct(row['overall'])} | "
                         f"{train_loss(run):.4f} | {wall} |")
        for m in MODELS:
            for bv in BUDGET_VARIANTS:
                for w in ("raw", "ema"):
                    v, p = budget.get((m, "vision", bv, w)), budget.get((m, "privileged", "budget", w))
                    if v and p and p[1]["overall"]["rate"] > 0:
                        frames = frames_label(bv)
                        lines.append(f"- {m}, {frames} frames, {w} weights: vision / privileged overall success = "
                                     f"{v[1]['overall']['rate'] / p[1]['overall']['rate']:.2f} (target >= 0.8)")
        lines.append("")
    replan = {v: rows for v in (*BUDGET_VARIANTS, *VARIANTS)
              if len(rows := [(label, json.loads(res.read_text())["settings"][0])
                              for label, res in replan_results(out, v) if res.exists()]) > (v not in BUDGET_VARIANTS)}
    if any(replan.values()):
        lines += ["## 7. Re-planning and chunk ensembling (eval only: the budget runs of section 6 with their EMA "
                  "weights, section 4's runs with their own)", "",
                  "The same run and episodes re-planned every H steps (chunk k = 8; the default H = 4), and with "
                  "ACT's temporal ensembling (re-planning every step, the executed action the exp(-M i)-weighted "
                  "mean of every chunk's action for that step, i = 0 the oldest), and with every plan of an episode "
                  "denoised from the same initial noise (`dustdata eval --noise episode`).", "",
                  "| run | frames | re-planning | " + " | ".join(CATEGORIES) + " | overall | act calls |",
                  "|---|---|---|" + "---|" * (len(CATEGORIES) + 2)]
        for v, rows in replan.items():
            for label, row in rows:
                lines.append(f"| {run_dir(out, 'dust', 'vision', 0, v).name} | {frames_label(v)} | {label} | "
                             + " | ".join(pct(row["categories"][c]) for c in CATEGORIES)
                             + f" | {pct(row['overall'])} | {row['act_calls']} |")
        lines.append("")
    prec = [(sigma, json.loads(res.read_text())["settings"][0]) for sigma in (0.0, *PRECISION_CM)
            if (res := out / "eval" / run_dir(out, "dust", "privileged", 0).name
                / ("" if sigma == 0 else f"precision-{sigma:g}cm") / "results.json").exists()]
    if len(prec) > 1 and (diag / "layout_spread.json").exists():
        sd = json.loads((diag / "layout_spread.json").read_text())["named_object_std_cm"]
        lines += ["## 8. How precisely must perception place the objects? (privileged `dust`, seed 0)", "",
                  f"The privileged run of section 2 ({args.steps} steps) evaluated with every object's x and y "
                  "offset by N(0, sigma) for the whole episode, as a perception that misplaces the objects of a new "
                  "layout would. A readout with that error would score R^2 = 1 - sigma^2 / var on the named "
                  f"object's position, whose spread over the training layouts is {sd[0]:.1f} cm (x) and "
                  f"{sd[1]:.1f} cm (y).", "",
                  "| position error sigma (cm) | equivalent R^2 x / y | " + " | ".join(TASKS) + " | "
                  + " | ".join(CATEGORIES) + " | overall |", "|---|---|" + "---|" * (len(TASKS) + len(CATEGORIES) + 1)]
        for sigma, row in prec:
            r2 = " / ".join(f"{1 - sigma ** 2 / v ** 2:.2f}" for v in sd)
            lines.append(f"| {sigma:g} | {r2} | " + " | ".join(pct(row["tasks"][t]) for t in TASKS) + " | "
                         + " | ".join(pct(row["categories"][c]) for c in CATEGORIES) + f" | {pct(row['overall'])} |")
        lines.append("")
    lines += which_table(out, args)
    ceil = [(name, variant, json.loads(res.read_text())["settings"][0]) for name, variant in
            (("roles (section 8's reference)", "base"), ("colours + the instruction's colours (binding)", "binding"),
             ("binding, keyframe-weighted loss", "binding_keyframe"),
             ("binding, 2 self-attention layers over the condition", "binding_fuse2"),
             ("binding, 100 demos per task", "binding_demos100"),
             ("binding, 2 self-attention layers, 100 demos per task", "binding_fuse2_demos100"),
             ("binding_fuse2, instruction dropout 0.15", "binding_fuse2_cfg"),
             *((f"binding_fuse2, instruction dropout 0.15, guidance {w:g}", f"binding_fuse2_cfg/g{w:g}")
               for w in GUIDANCE),
             ("binding_fuse2_demos100, the instruction as MiniLM's tokens", "binding_text_fuse2_demos100"),
             ("... with those tokens whitened (`arch.cond_whiten`)", "binding_text_fuse2_demos100_white"),
             ("binding_fuse2_demos100, the instruction as its words' one-hots (`--binding-words`)",
              "binding_words_fuse2_demos100"),
             ("... the same for 4500 steps", "binding_words_fuse2_demos100_steps4500"),
             ("roles, 2 self-attention layers, 400 demos per task, 4500 steps (the 400-demo vision runs' ceiling)",
              "roles_fuse2_demos400_steps4500"))
            if (res := out / "eval" / run_dir(out, "dust", "privileged", 0, variant.split("/")[0]).name
                / variant.partition("/")[2] / "results.json").exists()]
    if len(ceil) > 1:
        lines += ["## 10. The binding ceiling (privileged `dust`, seed 0, the same steps)", "",
                  "Exact object positions either way. `roles`: each token says which object the instruction names "
                  "(target, goal, other). `binding`: each token has the object's colour instead, and one more token "
                  "the instruction's named colours (`dustbench privileged --binding`), so the head must learn which "
                  "object a colour word picks out, as a vision policy must, with nothing left to perceive. The last row has the "
                  "instruction as MiniLM's token states instead of the named colours (`--binding-text`), as the vision "
                  "condition has it. Wall times beside other work are marked in the notes.", "",
                  "| scene tokens | " + " | ".join(TASKS) + " | " + " | ".join(CATEGORIES) + " | overall | train wall (s) |",
                  "|---|" + "---|" * (len(TASKS) + len(CATEGORIES) + 2)]
        for name, variant, row in ceil:
            lines.append(f"| {name} | " + " | ".join(pct(row["tasks"][t]) for t in TASKS) + " | "
                         + " | ".join(pct(row["categories"][c]) for c in CATEGORIES) + f" | {pct(row['overall'])} | "
                         f"{'' if '/' in variant else wall_of(run_dir(out, 'dust', 'privileged', 0, variant))} |")
        lines.append("")
    lines += heading_table(out)
    lines += probe_choice_table()
    notes = BENCH / "diagnosis_notes.md"
    if notes.exists():
        lines += [notes.read_text().rstrip(), ""]
    text = "\n".join(lines)
    (BENCH / "DIAGNOSIS.md").write_text(text)
    return text


def which_runs(out: Path, variants: list[str]) -> list[Path]:
    """Stage `which`'s runs: the privileged reference of section 8 and the binding ceiling, then the budget runs
    of `variants` on vision."""
    runs = [run_dir(out, "dust", "privileged", 0), run_dir(out, "dust", "privileged", 0, "binding")] \
        + [run_dir(out, "dust", "vision", 0, v) for v in variants]
    return [r for r in runs if (r / "summary.json").exists()]


def which_file(out: Path, run: Path | str, expert_steps: int = 0, first: int = 0) -> Path:
    """Where stage `which` writes a run's result: under its EMA weights where it kept them, else its raw ones
    (`-expert4`: the expert drove the first 4 steps); stage `first`'s `heading.json` beside it (`-first8`).
    `run` "expert": the scripted expert's."""
    name = run if isinstance(run, str) else run.name
    ema = not isinstance(run, str) and json.loads((run / "run.json").read_text())["config"].get("ema", 0)
    tail = f"-expert{expert_steps}" if expert_steps else f"-first{first}" if first else ""
    return out / "eval" / name / "which" / (("ema" if ema else "raw") + tail) / ("heading.json" if first else "which.json")


def which_stage(out: Path, run: Path | str, episodes: int, expert_steps: int = 0, first: int = 0) -> None:
    """Stage `which` (or `first`, with `first` steps) for one run (its EMA weights where it kept them):
    bench/which_object.py on every task."""
    from which_object import which

    res = which_file(out, run, expert_steps, first)
    if not res.exists():
        print(f"\n== which object: {getattr(run, 'name', run)} (expert steps {expert_steps}, first {first})", flush=True)
        weights = res.parent.name.split("-")[0]
        save(res, which(run, weights, episodes=episodes, expert_steps=expert_steps,
                        log=lambda line: print(line, flush=True), first=first))


def heading_table(out: Path) -> list[str]:
    """Section 11 from the kept heading.json files (stage `first`)."""
    from dustdata.sim.dustbench import TASKS
    from pipelines.evaluate import wilson

    found = sorted(out.glob("eval/*/which/*/heading.json"), key=lambda f: (f.parts[-4] != "expert", f))
    if not found:
        return []
    lines = [f"## 11. The choice alone: which object does the gripper set off toward? (`bench/which_object.py "
             f"--first {FIRST}`)", "",
             f"Every episode starts from the same home pose, so the way the gripper sets off is the policy's choice of "
             f"object, made from the frames and the instruction alone. The policy acts for the first {FIRST} control "
             f"steps only ({FIRST / 10:g} s); the episode counts for the candidate whose "
             f"direction from the gripper's start is nearest the way it moved. {FIRST_EPISODES} episodes per task (the "
             f"evaluation seeds, then more of the same seed set). Chance: 1/3 for three cubes or buttons, 1/2 for two "
             f"drawers or blocks, {100 * (3 / 3 + 3 / 2) / 6:.0f}% over the six tasks (push_zone always names block 0).",
             "", "| run | weights | " + " | ".join(f"{t} named / episodes" for t in TASKS)
             + " | named [95%] | gripper moved, median (cm) |", "|---|---|" + "---|" * (len(TASKS) + 2)]
    for f in found:
        r = json.loads(f.read_text())
        lo, hi = wilson(r["named"], r["episodes"])
        cells = [f"{r['tasks'][k]['named']}/{r['tasks'][k]['named'] + r['tasks'][k]['other']}" if k in r["tasks"]
                 else "-" for k in TASKS]
        lines.append(f"| {f.parts[-4]} | {f.parts[-2].split('-')[0]} | " + " | ".join(cells)
                     + f" | {100 * r['named'] / r['episodes']:.0f} [{100 * lo:.0f}, {100 * hi:.0f}] | "
                     f"{np.median([e['moved_cm'] for t in r['tasks'].values() for e in t['episodes']]):.1f} |")
    return lines + [""]


def probe_choice_table() -> list[str]:
    """Section 12 from bench/diagnosis/binding_probe.json (bench/binding_probe.py, run by hand)."""
    from dustdata.sim.dustbench import TASKS
    from pipelines.evaluate import wilson

    path = KEPT / "binding_probe.json"
    if not path.exists():
        return []
    every = json.loads(path.read_text())
    rows = {k: r for k, r in every.items() if "run" not in r}   # readers trained here
    runs = {k: r for k, r in every.items() if "run" in r}       # policy runs scored (--policy)
    lines = ["## 12. Can a reader trained on the answer choose? (`bench/binding_probe.py`)", "",
             "Small readers of the first frame (both cameras' raw cells, each with its position and camera) and the "
             "instruction (MiniLM's token states), trained on the training layouts' first frames with the answer "
             "given: `named`, the named object's xy; `way<K>`, the demo's own gripper displacement after K control "
             "steps (what the demos teach, with no label). Scored on 100 new layouts per task (seeds from 30000) by "
             "the candidate the answer picks (nearest to the xy; for a way, as section 11 counts). Readers: `set`, "
             "the instruction's sentence vector as the query of one cross-attention over the cells; `fuse`, two "
             "self-attention layers over cells, words and a readout token; `film`, the cells FiLM'd by the sentence "
             "vector, then `fuse`'s layers; `policy`, the vision policy's own condition path (raw patches FiLM'd, two "
             "layers at width 128, `arch.cond_aux`'s readout), `policy_nofilm` the same without the FiLM. Steps x "
             "batch, AdamW at lr 1e-3 (one-cycle) unless given, one seed.", "",
             "| reader | answer | layouts per task | cells | steps | " + " | ".join(TASKS)
             + " | choice [95%] | R^2 (x, y) | train loss | wall (s) |", "|---|---|---|---|---|" + "---|" * (len(TASKS) + 4)]
    for key, r in rows.items():
        n = r["test_per_task"] * len(r["per_task"])
        lo, hi = wilson(round(r["choice"] * n), n)
        cells = key.split("-")[3]
        lr = r.get("lr", 1e-3)
        steps = f"{r['steps']} x {r.get('batch', 128)}" + ("" if lr == 1e-3 else f", lr {lr:g}")
        lines.append(f"| {key.split('-')[0]} | {r['target']} | {r['layouts_per_task']} | {cells} | {steps} | "
                     + " | ".join(f"{100 * r['per_task'].get(t, float('nan')):.0f}" for t in TASKS)
                     + f" | {100 * r['choice']:.0f} [{100 * lo:.0f}, {100 * hi:.0f}] | {r['r2'][0]:.2f}, {r['r2'][1]:.2f} | "
                     f"{r['train_loss']:.4f} | {r['wall_s']} |")
    chance = next(iter(every.values()))["chance"]
    lines += ["", f"Chance: {100 * chance:.0f}%. The expert's own way after 4 steps picks the named object in "
                  f"98% of these layouts. Wall times on the AMD EPYC kind, a training run paused beside them.", ""]
    if runs:
        lines += ["The vision policies on the same held-out layouts, open loop (`binding_probe.py --policy`): from each "
                  "first frame and the home state, the way the first sampled chunk points after its 4th action "
                  "(`policy`), and for a run with `arch.cond_aux` the way its condition regression head's chunk points "
                  "(`head`: what the condition alone holds of the choice, whatever the action head makes of it).", "",
                  "| run | output | " + " | ".join(TASKS) + " | choice [95%] |", "|---|---|" + "---|" * (len(TASKS) + 1)]
        for key, r in runs.items():
            for name in ("policy", "head"):
                if name in r:
                    n = r["test_per_task"] * len(r[name]["per_task"])
                    lo, hi = wilson(round(r[name]["choice"] * n), n)
                    lines.append(f"| {r['run']} | {name} | " + " | ".join(
                        f"{100 * r[name]['per_task'].get(t, float('nan')):.0f}" for t in TASKS)
                        + f" | {100 * r[name]['choice']:.0f} [{100 * lo:.0f}, {100 * hi:.0f}] |")
        lines.append("")
    return lines


def which_table(out: Path, args) -> list[str]:
    """Section 9 from the kept which.json files."""
    from dustdata.sim.dustbench import TASKS

    found = sorted(out.glob("eval/*/which/*/which.json"), key=lambda f: (not f.parts[-4].startswith("dust-priv"), f))
    if not found:
        return []
    lines = ["## 9. Which object does the gripper go to? (`bench/which_object.py`, the same episodes)", "",
             "Per task, the episodes whose gripper came within 4 cm (xy) of the named object (`t`), of another "
             "candidate of the same kind (`o`: another cube, drawer, block or button; a pick counts until its fingers "
             "first close), or of none (`n`), and the successes (`s`). Where the policy reaches an object, `t / (t + o)` "
             "is how often it is the named one: chance is 1/3 for three cubes or buttons, 1/2 for two drawers or blocks. "
             f"`-expert{HANDOVER}`: the scripted expert drove the first {HANDOVER} control steps (0.4 s; it has set off "
             "toward the named object, ~5 cm, without reaching it), then the policy.",
             "", "| run | weights | " + " | ".join(f"{t} t/o/n (s)" for t in TASKS) + " | named among reached |",
             "|---|---|" + "---|" * (len(TASKS) + 1)]
    for f in found:
        r = json.loads(f.read_text())["tasks"]
        t = sum(r[k]["target"] for k in TASKS if k in r)
        o = sum(r[k]["other"] for k in TASKS if k in r)
        cells = [f"{r[k]['target']}/{r[k]['other']}/{r[k]['none']} ({r[k]['successes']})" if k in r else "-"
                 for k in TASKS]
        lines.append(f"| {f.parts[-4]} | {f.parts[-2]} | " + " | ".join(cells)
                     + f" | {t}/{t + o} = {100 * t / max(1, t + o):.0f}% |")
    return lines + [""]


def replan_results(out: Path, variant: str) -> list[tuple[str, Path]]:
    """Stage `replan`'s evaluations of the run `variant` (dust, vision; a budget run's EMA weights, a section-4 run's
    own): (label, results.json), the default H = 4 first."""
    base = out / "eval" / run_dir(out, "dust", "vision", 0, variant).name
    if variant not in BUDGET_VARIANTS:
        return [("H = 4 (default)", base / "results.json")] + [(f"H = {h}", base / f"h{h}" / "results.json")
                                                                for h in REPLAN_VARIANTS]
    return ([("H = 4 (default)", base / "ema" / "results.json")]
            + [(f"H = {h}", base / f"h{h}" / "ema" / "results.json") for h in REPLAN["horizons"]]
            + [(f"ensemble M = {m:g}, H = 1", base / f"e{m:g}" / "ema" / "results.json") for m in REPLAN["ensembles"]]
            + [(f"H = {h}, one noise per episode", base / ("" if h == 4 else f"h{h}") / "noise-episode" / "ema"
                / "results.json") for h in REPLAN["noise"]])


def train_loss(run: Path) -> float:
    """The mean action loss over the last 20% of the logged steps (from bench/diagnosis/'s train_loss.json)."""
    if (kept := run / "train_loss.json").exists():
        return json.loads(kept.read_text())["loss_action_last20"]
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x.strip()]
    rows = [r["loss_action"] for r in rows if "loss_action" in r]
    return float(np.mean(rows[-max(1, len(rows) // 5):]))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=REPO / "out" / "diag")
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--episodes", type=int, default=10, help="evaluation episodes per task (seed set 0)")
    p.add_argument("--seeds", type=int, default=1, help="training seeds of each ceiling run")
    p.add_argument("--stages", default=",".join(STAGES))
    p.add_argument("--models", default=",".join(MODELS))
    p.add_argument("--towers", default="tiny", help="towers the probes read (tiny, mae; the set probe also `patches`: "
                   "the raw frames' cells, as `frames = \"patches\"` gives them)")
    p.add_argument("--variants", default="", help=f"stage `changes`: recipe changes to train and evaluate with "
                   f"`dust` on vision, each alone ({', '.join(v for v in VARIANTS if v != 'base')})")
    p.add_argument("--budget-steps", type=int, default=3500,
                   help="stage `budget`: the steps of 30 minutes of training on this machine (default %(default)s)")
    p.add_argument("--conditions", default="privileged,vision", help="stage `budget`: which conditions, in order")
    p.add_argument("--budget-variants", default="budget", help=f"stage `budget`: which recipes ({', '.join(BUDGET_VARIANTS)}; "
                   "all but `budget` on the vision condition only)")
    p.add_argument("--binding-variants", default=",".join(BINDING_VARIANTS),
                   help="stage `binding`: which variants, in order (default: all)")
    p.add_argument("--report-only", action="store_true")
    p.add_argument("--report-to", type=Path, default=REPO,
                   help="the checkout whose bench/diagnosis/ and bench/DIAGNOSIS.md receive the results (default: "
                        "this script's). Run from a copy of the code, name the working checkout here, or what the "
                        "copy kept is lost with it")
    args = p.parse_args()
    global BENCH, KEPT, EARLIER
    BENCH = args.report_to.resolve() / "bench"
    KEPT, EARLIER = BENCH / "diagnosis", BENCH / "diagnosis_earlier.md"
    seeds = list(range(args.seeds))
    if not args.report_only:
        d = data(args.out)
        stages = args.stages.split(",")
        if "harness" in stages:
            harness(args.out, d, args.episodes)
            report(args.out, args, seeds)
        if "setprobe" in stages:   # the frame tokens as the head sees them: a set, with and without positions
            for tower in args.towers.split(","):
                set_probes(args.out, d, tower)
                report(args.out, args, seeds)
        if "probes" in stages:
            for tower in args.towers.split(","):
                probes(args.out, d, tower)
                report(args.out, args, seeds)
        for seed in seeds:
            for cond in ("privileged", "vision"):
                for model in args.models.split(","):
                    if "ceiling" in stages:
                        closed_loop(args.out, train(args.out, d, model, cond, seed, args.steps), args.episodes)
                    if "openloop" in stages and (run_dir(args.out, model, cond, seed) / "summary.json").exists():
                        held = d["robot_heldout-priv"] if cond == "privileged" else d["robot_heldout"]
                        open_loop(args.out, run_dir(args.out, model, cond, seed), held)
                    report(args.out, args, seeds)
        if "horizon" in stages:   # eval only: the same runs re-planning more or less often
            for cond in CONDITIONS:
                run = run_dir(args.out, "dust", cond, 0)
                if (run / "summary.json").exists():
                    for h in HORIZONS:
                        closed_loop(args.out, run, args.episodes, h)
                        report(args.out, args, seeds)
        if "changes" in stages:
            for variant in [v for v in args.variants.split(",") if v]:
                run = train(args.out, d, "dust", "vision", 0, VARIANTS[variant][1].get("steps", args.steps), variant)
                closed_loop(args.out, run, args.episodes)
                open_loop(args.out, run, tower_data(args.out, d, VARIANTS[variant][0])["robot_heldout"])
                report(args.out, args, seeds)
        if "choice" in stages:   # train, then the choice alone: for runs that learn the first steps only
            for variant in [v for v in args.variants.split(",") if v]:
                run = train(args.out, d, "dust", "vision", 0, VARIANTS[variant][1].get("steps", args.steps), variant)
                which_stage(args.out, run, FIRST_EPISODES, first=FIRST)
                report(args.out, args, seeds)
        if "budget" in stages:   # privileged first: its ceiling says what the vision run can reach
            for variant in args.budget_variants.split(","):
                for cond in args.conditions.split(","):
                    conditions = CONDITIONS if variant == "budget" else \
                        ("privileged",) if variant.startswith("budget_binding") else ("vision",)
                    if cond not in conditions:
                        continue
                    for model in args.models.split(","):
                        run = train(args.out, d, model, cond, 0, args.budget_steps, variant)
                        for weights in ("ema", "raw"):
                            closed_loop(args.out, run, args.episodes, weights=weights)
                            report(args.out, args, seeds)
                        for w in GUIDANCE if VARIANTS[variant][1].get("instruction_dropout") else ():
                            closed_loop(args.out, run, args.episodes, weights="ema", guidance=w)
                            report(args.out, args, seeds)
        if "precision" in stages:   # how precisely must perception place the objects?
            run = train(args.out, d, "dust", "privileged", 0, args.steps)
            closed_loop(args.out, run, args.episodes)
            precision(args.out, d, run, args.episodes)
            report(args.out, args, seeds)
        if "binding" in stages:   # the binding ceiling: privileged positions, the named object to find by colour
            for variant in args.binding_variants.split(","):
                if variant not in BINDING_VARIANTS:
                    raise SystemExit(f"unknown binding variant {variant!r} ({', '.join(BINDING_VARIANTS)})")
                run = train(args.out, d, "dust", "privileged", 0, args.steps, variant)
                closed_loop(args.out, run, args.episodes)
                report(args.out, args, seeds)
                for w in GUIDANCE if VARIANTS[variant][1].get("instruction_dropout") else ():
                    closed_loop(args.out, run, args.episodes, guidance=w)
                    report(args.out, args, seeds)
        if "which" in stages:   # eval only: which object the gripper goes to (the named one, another, none)
            for run in which_runs(args.out, args.budget_variants.split(",")):
                for steps in (0, HANDOVER) if "-vision-" in run.name else (0,):
                    which_stage(args.out, run, args.episodes, steps)
                    report(args.out, args, seeds)
        if "first" in stages:   # eval only: the choice alone, the expert and each --variants run
            for run in ["expert"] + [run_dir(args.out, "dust", "privileged" if v in BINDING_VARIANTS else "vision", 0, v)
                                     for v in args.variants.split(",") if v]:
                if run == "expert" or (run / "summary.json").exists():
                    which_stage(args.out, run, FIRST_EPISODES, first=FIRST)
                    report(args.out, args, seeds)
        if "replan" in stages:   # eval only: a budget run re-planned more or less often, and ensembled
            for variant in [v for v in args.variants.split(",") if v and v not in BUDGET_VARIANTS]:
                run = run_dir(args.out, "dust", "vision", 0, variant)   # a section-4 run: its exec horizons
                for h in REPLAN_VARIANTS if (run / "summary.json").exists() else ():
                    closed_loop(args.out, run, args.episodes, h)
                    report(args.out, args, seeds)
            for variant in args.budget_variants.split(","):
                run = run_dir(args.out, "dust", "vision", 0, variant)
                if (run / "summary.json").exists():
                    for h in REPLAN["noise"]:
                        closed_loop(args.out, run, args.episodes, None if h == 4 else h, weights="ema", noise="episode")
                        report(args.out, args, seeds)
                    for h in REPLAN["horizons"]:
                        closed_loop(args.out, run, args.episodes, h, weights="ema")
                        report(args.out, args, seeds)
                    for m in REPLAN["ensembles"]:
                        closed_loop(args.out, run, args.episodes, weights="ema", ensemble=m)
                        report(args.out, args, seeds)
    print(report(args.out, args, seeds))
    return 0


if __name__ == "__main__":
    sys.exit(main())
