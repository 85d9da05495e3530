"""The `dustdata` command: one CLI, one verb per job, `--help` on each."""
from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import fields

import schemas
from dustdata import __version__
from dustdata.convert import ConvertError, parse_size
from dustdata.embed import EmbedError
from dustdata.embed.tower import FitConfig
from dustdata.embed.tower import __doc__ as tower_doc
from dustdata.episode import EpisodeError
from dustdata.samples import DEFAULT_JPEG_QUALITY, MemberError
from dustdata.shards.manifest import DatasetError
from dustdata.shards.writer import DEFAULT_MAX_SHARD_BYTES, DEFAULT_MAX_SHARD_SAMPLES, DatasetWriter
from dustdata.viz import RecordingError

EPILOG = """\
typical flow:
  dustdata probe logs/                             # what is in the logs; prints a config to start from
  dustdata convert mcap logs/ --config map.yaml -o data/demo   # or rosbag, bridge, video, egodex, lerobot, rlds
  dustdata validate data/demo                      # trust it: hashes, decodes, shapes, timestamps
  dustdata embed data/demo --embedder siglip:DIR   # frozen frame embeddings (the world-model target)
  dustdata stats data/demo                         # exact normalization statistics -> stats.json
  dustdata inspect data/demo --png demo.png        # look at it
  dustdata inspect data/demo --rerun demo.rrd --episodes 0-2   # or scrub episodes in rerun: rerun demo.rrd
"""

CONFIG_EXAMPLE = """\
config (YAML):
  embodiment: franka_fr3_joint      # or a path to an embodiment JSON file
  rate_hz: 15                       # the control clock; or "camera:side" to tick on a camera's frames
  time: header                      # header (header.stamp) | log (log/receive time)
  tolerance_ms: 50                  # max skew between a tick and the sample used for it
  instruction: "pick up the cube"   # or {metadata: key} | {topic: /instruction}
  cameras:
    side:  {topic: /cam_side/image_raw}               # Image or CompressedImage, detected
    wrist: {topic: /cam_wrist/image_raw/compressed}
    resize: [224, 224]                                # [height, width]
  state:
    - {topic: /joint_states, joints: [fr3_joint1, ..., fr3_joint7]}
    - {topic: /gripper/width, field: data, binarize: 0.04}  # < 0.04 -> 1 (closed)
  action:
    from: next_state                # a_t = state at t+1; or a list of streams like state
  split: {gap_s: 1.0}               # a gap longer than this in any stream ends the episode
"""

USER_ERRORS = (DatasetError, EpisodeError, MemberError, ConvertError, EmbedError,
               schemas.SchemaError, RecordingError)


def _bytes(text: str) -> int:
    units = {"k": 1 << 10, "m": 1 << 20, "g": 1 << 30}
    t = text.strip().lower().rstrip("b").rstrip("i")
    mult = units.get(t[-1:], 1)
    try:
        return int(float(t[:-1] if t[-1:] in units else t) * mult)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a size such as 512M or 1G, got {text!r}") from None


def add_writer_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("output")
    g.add_argument("-o", "--out", required=True, help="output dataset folder (created; resumed if interrupted)")
    g.add_argument("--k", type=int, default=None, help="action chunk length (default: the embodiment's, 16)")
    g.add_argument("--jpeg-quality", type=int, default=DEFAULT_JPEG_QUALITY, help="JPEG quality 1-100 (default %(default)s)")
    g.add_argument("--max-shard-bytes", type=_bytes, default=DEFAULT_MAX_SHARD_BYTES,
                   help="roll over to a new shard before this size, at an episode boundary (default 256M)")
    g.add_argument("--max-shard-samples", type=int, default=DEFAULT_MAX_SHARD_SAMPLES,
                   help="and before this many samples (default: no limit)")
    g.add_argument("--on-error", choices=("fail", "skip"), default="fail",
                   help="fail: stop at the first bad source; skip: record it in the manifest's failures and go on")
    g.add_argument("--overwrite", action="store_true", help="replace what is in the output folder")
    g.add_argument("--workers", type=int, default=1,
                   help="processes that decode and encode sources in parallel (same bytes for any number)")
    g.add_argument("--part", default=None, metavar="I/N",
                   help="convert only the deterministic share I of N (0-based) of the sources, for array jobs; "
                        "join the parts with dustdata merge")


def make_writer(args, settings: dict, k_default: int) -> DatasetWriter:
    if not 1 <= args.jpeg_quality <= 100:
        raise DatasetError(f"--jpeg-quality must be 1-100, got {args.jpeg_quality}")
    return DatasetWriter(args.out, settings=settings, k=args.k or k_default, jpeg_quality=args.jpeg_quality,
                         max_shard_bytes=args.max_shard_bytes, max_shard_samples=args.max_shard_samples,
                         overwrite=args.overwrite)


def cmd_convert_synthetic(args) -> int:
    from dustdata.convert import run, synthetic, take_part
    from dustdata.embodiment import Embodiment

    emb = Embodiment.resolve(args.embodiment)
    settings = {"converter": "synthetic", "embodiment": emb.name, "episodes": args.episodes,
                "frames": args.frames, "size": list(args.size), "seed": args.seed, "part": args.part}
    sources = take_part(synthetic.sources(args.episodes, args.seed), args.part)
    with make_writer(args, settings, emb.k) as writer:
        counts = run(sources, synthetic.reader(emb, args.frames, args.size), writer, args.on_error,
                     workers=args.workers)
    _report_conversion(args.out, writer, counts)
    return 0


def cmd_convert_log(args) -> int:
    from dustdata.convert import run, take_part
    from dustdata.convert.logs import find_sources
    from dustdata.convert.teleop import TeleopReader, load_config
    from dustdata.embodiment import Embodiment

    config = load_config(args.config)
    options = {"default_typestore": args.typestore} if args.kind == "rosbag" else {}
    sources = take_part([str(p) for p in find_sources(args.src, args.kind)], args.part)
    if not sources:
        raise ConvertError(f"no {args.kind} sources found in {' '.join(args.src)}")
    settings = {"converter": args.kind, "config": config, "part": args.part, **options}
    with make_writer(args, settings, Embodiment.resolve(config["embodiment"]).k) as writer:
        counts = run(sources, TeleopReader(config, args.kind, options, args.jpeg_quality), writer, args.on_error,
                     label=f"converting {args.kind}", workers=args.workers)
    _report_conversion(args.out, writer, counts)
    return 0


# Converter kinds that follow the Plan protocol (dustdata.convert.Plan): one module each.
PLAN_KINDS = ("bridge", "video", "egodex", "lerobot", "rlds")


def cmd_convert_plan(args) -> int:
    import importlib

    from dustdata.convert import run, take_part

    plan = importlib.import_module(f"dustdata.convert.{args.kind}").plan(args)
    sources = take_part(plan.sources, args.part)
    if not sources:
        raise ConvertError(f"no {args.kind} sources found")
    with make_writer(args, dict(plan.settings, converter=args.kind, part=args.part), plan.k) as writer:
        counts = run(sources, plan.read, writer, args.on_error, label=f"converting {args.kind}",
                     workers=args.workers)
    _report_conversion(args.out, writer, counts)
    return 0


def _report_conversion(out, writer: DatasetWriter, counts: dict) -> None:
    t = writer.manifest["totals"]
    resumed = f", {counts['resumed']} sources resumed from an earlier run" if counts["resumed"] else ""
    print(f"{out}: {t['episodes']} episodes, {t['samples']} samples in {t['shards']} shards "
          f"({t['bytes'] / 1e6:.1f} MB); {counts['failed']} sources failed{resumed}")


def _shard_count(root) -> int | None:
    from dustdata.shards.manifest import load_manifest

    try:
        return len(load_manifest(root)["shards"])
    except DatasetError:
        return None  # the verb itself reports why


def cmd_probe(args) -> int:
    from dustdata.probe import probe

    return probe(args.src, typestore=args.typestore, as_json=args.json, write_config=args.write_config)


def cmd_validate(args) -> int:
    from dustdata.progress import progress
    from dustdata.validate import validate

    with progress("validating", total=_shard_count(args.dataset), unit="shards") as bar:
        problems = validate(args.dataset, workers=args.workers, on_shard=bar.advance)
    for p in problems:
        print(p)
    if problems:
        print(f"{args.dataset}: INVALID, {len(problems)} problem(s)", file=sys.stderr)
        return 1
    print(f"{args.dataset}: valid")
    return 0


def cmd_stats(args) -> int:
    from dustdata import stats
    from dustdata.progress import progress

    with progress("reading state/action", total=_shard_count(args.dataset), unit="shards") as bar:
        result = stats.compute(args.dataset, on_shard=bar.advance)
    path = stats.write(args.dataset, result, args.out)
    for name, entry in result["embodiments"].items():
        for which, s in entry.items():
            print(f"{name} {which}: {s['count']} values x {len(s['names'])} dims")
    print(f"wrote {path}")
    return 0


def cmd_merge(args) -> int:
    from dustdata.merge import merge

    m = merge(args.datasets, args.out, copy=args.copy, overwrite=args.overwrite)
    t = m["totals"]
    how = "copied" if args.copy else "referenced"
    print(f"{args.out}: {len(args.datasets)} datasets, {t['episodes']} episodes, {t['samples']} samples, "
          f"{t['shards']} shards ({how})")
    return 0


def cmd_embed_condition(args) -> int:
    from dustdata.embed.vlm import embed_condition

    if not args.out:
        raise EmbedError(f"--condition {args.condition}: writes a new dataset; pass -o OUT")
    if getattr(args, "part", None) is not None or getattr(args, "finish", False):
        raise EmbedError("--condition runs as one process; --part/--finish split the frame embedding only")
    if not args.condition.startswith("vlm:"):
        raise EmbedError(f"--condition {args.condition!r}: expected vlm:DIR (a local vision-language model folder)")
    cameras = [c for c in args.cameras.split(",") if c] if args.cameras else None
    m = embed_condition(args.dataset, args.out, args.condition, layer=args.layer, cameras=cameras,
                        trust_remote_code=args.trust_remote_code, batch_size=args.batch_size, device=args.device,
                        frames={"embedder": args.embedder, "batch_size": args.batch_size, "device": args.device,
                                "workers": args.workers})
    c = m["condition"]
    print(f"{args.out}: {m['totals']['samples']} samples conditioned on {c['architecture']} layer {c['layer']}/"
          f"{c['layers']} over {','.join(c['cameras'])} + the instruction (up to {c['tokens']} tokens x {c['dim']}, "
          f"{{key}}.cond.npy)")
    return 0


def cmd_embed(args) -> int:
    if getattr(args, "condition", None):
        return cmd_embed_condition(args)
    from dustdata.embed import parts
    from dustdata.embed.run import embed
    from dustdata.shards.manifest import load_manifest

    before = load_manifest(args.dataset)
    cameras = [c for c in args.cameras.split(",") if c] if args.cameras else None
    if args.part is not None or args.finish or parts.torchrun_env() is not None:
        m = parts.cli(args, cameras)  # None: this process ran a part (and said so)
        if m is None:
            return 0
    else:
        m = embed(args.dataset, args.out, embedder=args.embedder, cameras=cameras, batch_size=args.batch_size,
                  device=args.device, workers=args.workers, force=args.force)
    e, where = m["embedder"], args.out or args.dataset
    if m == before:
        print(f"{args.dataset}: already embedded with {e['name']} (cameras {','.join(e['cameras'])}); nothing to do")
        return 0
    print(f"{where}: {m['totals']['samples']} samples x {len(e['cameras'])} cameras embedded with {e['name']} "
          f"({e['tokens']} tokens x {e['dim']}, target camera {e['target_camera']}); "
          f"{e['instructions']['count']} instructions in {e['instructions']['path']}")
    return 0


def cmd_tower_fit(args) -> int:
    from dustdata.embed.tower import fit
    from dustdata.progress import progress

    cfg = FitConfig(**{f.name: getattr(args, f.name) for f in fields(FitConfig)})
    cameras = [c for c in args.cameras.split(",") if c] if args.cameras else None
    with progress("fitting tower", total=cfg.steps, unit="steps") as bar:
        summary = fit(args.dataset, args.out, cameras=cameras, cfg=cfg, bar=bar)
    print(f"{args.out}: a SigLIP-architecture tower ({cfg.hidden} wide, {cfg.layers} layers) fitted by masked image "
          f"modelling on {summary['frames']} frames for {summary['steps']} steps (loss {summary['loss_first']:.3f} -> "
          f"{summary['loss_last']:.3f}); embed with: dustdata embed DATASET --embedder siglip:{args.out}")
    return 0


def cmd_inspect(args) -> int:
    from dustdata.inspect import inspect

    return inspect(args.dataset, png=args.png, as_json=args.json, rerun=args.rerun, episodes=args.episodes)


def cmd_embodiments(args) -> int:
    from dustdata.embodiment import Embodiment

    if args.name:
        print(json.dumps(Embodiment.resolve(args.name).spec, indent=2))
        return 0
    for name in schemas.registered_embodiments():
        e = Embodiment.resolve(name)
        action = f"action {e.action_dim}" if e.has_action else "no action"
        print(f"{e.id:4d}  {name:22s} state {e.state_dim:2d}  {action:10s}  {e.rate_hz:g} Hz  "
              f"k={e.k}  cameras {','.join(e.cameras) or 'any'}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    fmt = argparse.RawDescriptionHelpFormatter
    p = argparse.ArgumentParser(prog="dustdata", description="Robot logs, videos and human hand recordings -> "
                                "WebDataset shards for DUST; and the tools to trust them.", epilog=EPILOG,
                                formatter_class=fmt)
    p.add_argument("--version", action="version", version=f"dustdata {__version__}")
    p.add_argument("-v", "--verbose", action="store_true", help="log more")
    verbs = p.add_subparsers(dest="verb", metavar="VERB", required=True)

    conv = verbs.add_parser("convert", help="convert a source into a dataset", formatter_class=fmt,
                            description="Convert a source into a dataset of the shard contract.")
    kinds = conv.add_subparsers(dest="kind", metavar="KIND", required=True)
    syn = kinds.add_parser("synthetic", help="generated episodes (no input files): for demos and tests",
                           formatter_class=fmt, description="Generate episodes of a moving object seen by each "
                           "camera of the embodiment, with smooth joint motion and action = next state.")
    syn.add_argument("--embodiment", default="franka_fr3_joint", help="registered name or path to a JSON spec")
    syn.add_argument("--episodes", type=int, default=8, help="number of episodes (default %(default)s)")
    syn.add_argument("--frames", type=int, default=48, help="frames per episode (default %(default)s)")
    syn.add_argument("--size", type=parse_size, default=(96, 96), help="frame size HxW (default 96x96)")
    syn.add_argument("--seed", type=int, default=0)
    add_writer_args(syn)
    syn.set_defaults(fn=cmd_convert_synthetic)

    for kind, what in (("mcap", "MCAP files (ROS 2 CDR, ROS 1, JSON, protobuf channels)"),
                       ("rosbag", "ROS 1 .bag files and ROS 2 bag folders (sqlite3 or mcap storage)")):
        c = kinds.add_parser(kind, help=f"teleop logs: {what}", formatter_class=fmt,
                             description=f"Convert teleop logs ({what}) by a topic-map config: cameras, state "
                             "and action streams synced onto one control clock. One file (or bag) is one "
                             "episode unless split.gap_s splits it. Run `dustdata probe SRC` first: it prints "
                             "a config to start from.", epilog=CONFIG_EXAMPLE)
        c.add_argument("src", nargs="+", help="files, bag folders, or folders searched recursively")
        c.add_argument("--config", required=True, help="topic-map YAML (see below)")
        if kind == "rosbag":
            c.add_argument("--typestore", default="ROS2_HUMBLE",
                           help="message types for bags without definitions (a rosbags Stores name)")
        add_writer_args(c)
        c.set_defaults(fn=cmd_convert_log)

    import importlib

    for kind in PLAN_KINDS:
        module = importlib.import_module(f"dustdata.convert.{kind}")
        c = kinds.add_parser(kind, help=module.HELP, formatter_class=fmt, description=module.__doc__)
        module.add_arguments(c)
        add_writer_args(c)
        c.set_defaults(fn=cmd_convert_plan)

    pr = verbs.add_parser("probe", help="what is in a log: topics, types, rates, image sizes; a config to start",
                          description="List per topic the message type, encoding, count, rate and time span "
                          "(and image size and encoding), then print a suggested topic-map config that "
                          "`dustdata convert` accepts as it is.")
    pr.add_argument("src", nargs="+", help="MCAP files, rosbags (ROS 1 .bag or ROS 2 folders), or folders")
    pr.add_argument("--typestore", default="ROS2_HUMBLE", help="types for rosbags without definitions")
    pr.add_argument("--json", action="store_true", help="print what was found as JSON")
    pr.add_argument("--write-config", default=None, metavar="FILE",
                    help="also write the first log's suggested config to FILE (YAML)")
    pr.set_defaults(fn=cmd_probe)

    v = verbs.add_parser("validate", help="check every shard, member, shape, hash and count",
                         description="Check a dataset against the contract; print every problem with "
                         "shard/key/member. Exit 1 if there is any.")
    v.add_argument("dataset")
    v.add_argument("--workers", type=int, default=1, help="check shards in this many processes")
    v.set_defaults(fn=cmd_validate)

    s = verbs.add_parser("stats", help="exact per-dimension state/action statistics -> stats.json",
                         description="Compute exact per-embodiment, per-dimension mean/std/min/max/q01/q99 of "
                         "state and action from the .npy members only; write DATASET/stats.json and record it "
                         "in the manifest (or write only to -o FILE).")
    s.add_argument("dataset")
    s.add_argument("-o", "--out", default=None, help="write here instead of DATASET/stats.json (manifest untouched)")
    s.set_defaults(fn=cmd_stats)

    m = verbs.add_parser("merge", help="join datasets of one contract into one manifest",
                         description="Join datasets (e.g. the parts of a --part I/N conversion) into one. "
                         "Shards are referenced by relative path unless --copy.")
    m.add_argument("datasets", nargs="+")
    m.add_argument("-o", "--out", required=True)
    m.add_argument("--copy", action="store_true", help="copy the shards into OUT (sha256 checked)")
    m.add_argument("--overwrite", action="store_true")
    m.set_defaults(fn=cmd_merge)

    em = verbs.add_parser("embed", help="add frozen vision embeddings to every sample; embed the instructions",
                          description="Add {key}.{camera}.emb.npy (float16 [64, dim], the 2x2-pooled tokens of "
                          "that frame) to every sample, and write instructions.safetensors (one row per unique "
                          "instruction) beside the manifest. Into -o OUT (a new dataset) or in place; resumable "
                          "shard by shard; the manifest records the embedder's provenance.")
    em.add_argument("dataset")
    em.add_argument("-o", "--out", default=None, help="write a new dataset folder here (default: in place)")
    em.add_argument("--embedder", default="tiny", metavar="NAME[:PATH]",
                    help="tiny (random features, for tests), siglip:/path or dinov2:/path (default %(default)s)")
    em.add_argument("--cameras", default=None, help="comma-separated cameras to embed (default: all)")
    em.add_argument("--batch-size", type=int, default=32, help="images per forward pass (default %(default)s)")
    em.add_argument("--device", default="cpu", help="cpu or cuda (default %(default)s)")
    em.add_argument("--workers", type=int, default=1, help="threads decoding JPEGs ahead of the encoder")
    em.add_argument("--force", action="store_true", help="replace embeddings made by another embedder")
    em.add_argument("--part", default=None, metavar="I/N",
                    help="embed only part I of N (0-based, as convert's --part: the shards whose index is I mod N) "
                         "into -o OUT, for array jobs on a shared folder; the manifest is left to --finish")
    em.add_argument("--finish", action="store_true",
                    help="after every --part I/N is done (same other options): check them, write the instruction "
                         "table and the manifest; the result is byte-identical to one process's embed. Under "
                         "torchrun neither is needed: rank r does part r/WORLD_SIZE and rank 0 finishes")
    em.add_argument("--condition", default=None, metavar="vlm:DIR",
                    help="instead: write {key}.cond.npy, a frozen local VLM's token states of one LLM layer over the "
                         "frames and the instruction (the `vlm` condition), into -o OUT; frame-embeds first if needed")
    em.add_argument("--layer", type=int, default=None,
                    help="with --condition: the LLM layer (1..N, negative from the end; default N // 2)")
    em.add_argument("--trust-remote-code", action="store_true",
                    help="with --condition: run the model code shipped in the VLM folder (auto_map)")
    em.set_defaults(fn=cmd_embed)

    t = verbs.add_parser("tower", help="fit a frozen vision tower on a dataset's frames (no download needed)")
    tv = t.add_subparsers(dest="tower_verb", metavar="VERB", required=True)
    tf = tv.add_parser("fit", help="masked image modelling of a small SigLIP tower; then embed --embedder siglip:DIR",
                       formatter_class=fmt, description=tower_doc)
    tf.add_argument("dataset", help="a converted dataset (its JPEG frames are read)")
    tf.add_argument("-o", "--out", required=True, help="the checkpoint folder to write (config.json, model.safetensors)")
    tf.add_argument("--cameras", default=None, help="comma-separated cameras whose frames are used (default: all)")
    for f in fields(FitConfig):
        tf.add_argument(f"--{f.name.replace('_', '-')}", type=type(f.default), default=f.default,
                        help="(default %(default)s)")
    tf.set_defaults(fn=cmd_tower_fit)

    i = verbs.add_parser("inspect", help="summary table, contact sheet and trajectory plot",
                         description="Summarize a dataset: episodes, samples, shards, embodiments, cameras, "
                                     "instructions, per-dimension ranges, failures.")
    i.add_argument("dataset")
    i.add_argument("--png", default=None, help="write a contact sheet and a state/action plot to this PNG")
    i.add_argument("--json", action="store_true", help="print the summary as JSON")
    i.add_argument("--rerun", default=None, metavar="OUT.rrd",
                   help="write a rerun recording of episodes (frames, state/action per dim, instruction, sync "
                        "skew) on their own timelines; open it with `rerun OUT.rrd`")
    i.add_argument("--episodes", default=None, metavar="SEL",
                   help="the episodes --rerun records: comma-separated indices, ranges A-B (inclusive), uids, "
                        "or all (default: the first)")
    i.set_defaults(fn=cmd_inspect)

    e = verbs.add_parser("embodiments", help="list the registered embodiments, or show one spec")
    e.add_argument("name", nargs="?", help="a registered name or a path to an embodiment JSON file")
    e.set_defaults(fn=cmd_embodiments)
    # listed here for `dustdata --help`; `main` hands their argv to pipelines (see DELEGATED)
    for verb, text in (("train", "train DUST or a baseline from a TOML config (pretrain / finetune, torchrun)"),
                       ("eval", "closed-loop evaluation of a trained run on DustBench"),
                       ("serve", "a trained run as an openpi-compatible websocket policy server"),
                       ("demo", "the whole toolkit on DustBench: record, convert, embed, train, eval, report")):
        verbs.add_parser(verb, help=f"{text}; see `dustdata {verb} --help`", add_help=False)
    return p


# Verbs whose parsers live beside their code in `pipelines` (they import torch): argv goes through as is.
DELEGATED = {"train": "pipelines.train", "eval": "pipelines.evaluate", "serve": "pipelines.serve",
             "demo": "pipelines.demo"}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in DELEGATED:
        import importlib

        return importlib.import_module(DELEGATED[argv[0]]).main(argv[1:])
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="dustdata: %(levelname)s: %(message)s")
    try:
        return args.fn(args)
    except USER_ERRORS as exc:
        print(f"dustdata: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("dustdata: interrupted; re-run the same command to resume", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # `dustdata inspect ... | head`: the reader left; stop quietly.
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())
