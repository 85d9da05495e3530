"""A frozen vision-language model's token states as the condition Phi_t (`vlm:DIR`), as GR00T N1.5 does with Eagle.

    vlm = load_vlm("vlm:/models/smolvlm")                        # a LOCAL folder; nothing is downloaded
    out = vlm.embed([([side, wrist], "pick up the cube")])        # {"tokens": f16 [B, L, D], "mask": bool [B, L]}
    embed_condition("data/robot-emb", "data/robot-vlm", "vlm:/models/smolvlm")   # + {key}.cond.npy per sample

Any transformers VLM whose processor takes `text=` and `images=` loads: the model class is the one
config.json's `architectures` names (else AutoModelForImageTextToText / AutoModelForVision2Seq);
custom code (`auto_map`) runs only with `trust_remote_code=True`. The model runs frozen (eval,
inference mode, float32; autocast on CUDA) on one prompt per sample: one image per condition camera,
in the layout's camera order, then the instruction, through the processor's chat template (one user
turn, `add_generation_prompt=True`) or, without one, `{image_token} x n_cams + "\n" + instruction`.

The condition is the residual stream after decoder layer `layer` of the language model (1..N; negative
counts from the end; default N // 2, the middle, as GR00T N1.5 reads Eagle's LLM at a middle layer). A
forward hook on that layer stops the pass there, so the layers above it never run. Every token of the
prompt is kept: the image tokens and the text tokens (the LLM has mixed them), right-padded in a batch
with the attention mask, so a sample's tokens do not depend on what it is batched with.

Storage (`embed_condition`): `{key}.cond.npy`, float16 [n, D], variable length n: only the sample's
real tokens, no padding, so no mask member (the mask is folded in: every stored row is real). The
manifest's `condition` records the provenance and `tokens`, the largest n of the dataset; the loader
pads each sample to the mixture's largest with cond_mask False (pipelines/condition.py: vlm_condition).
"""
from __future__ import annotations

import contextlib
import hashlib
import inspect
import json
import logging
import shutil
from pathlib import Path

import numpy as np
import torch

import dustdata
from dustdata.embed import EmbedError, quiet_loading
from dustdata.embed.vision import _files_sha256

log = logging.getLogger(__name__)

MEMBER = "cond.npy"
HOWTO = ("download the model on a machine with network (`huggingface-cli download ORG/NAME --local-dir DIR`), "
         "copy DIR here and pass vlm:DIR")
PLAIN_PROMPT = "{images}\n{instruction}"
# Files of a checkpoint folder that decide how a prompt becomes tokens (hashed as `processor_sha256`).
PROCESSOR_FILES = ("tokenizer.json", "tokenizer_config.json", "special_tokens_map.json", "added_tokens.json",
                   "vocab.json", "merges.txt", "tokenizer.model", "spiece.model", "processor_config.json",
                   "preprocessor_config.json", "chat_template.json", "chat_template.jinja")
# Provenance entries that do not change the condition's space (where the folder is, dataset-specific counts).
UNMATCHED = ("model", "tokens", "image_tokens", "tool_version", "readout", "member", "storage")


class _Stop(Exception):
    """Raised by the layer hook: the rest of the forward pass is not needed."""


def strip_spec(spec: str) -> str:
    return spec[4:] if spec.startswith("vlm:") else spec


def match_key(provenance: dict) -> dict:
    """What makes two VLM conditions one space (the same weights, processor, layer, prompt and cameras)."""
    return {k: v for k, v in provenance.items() if k not in UNMATCHED}


def _local_folder(spec: str) -> Path:
    raw = strip_spec(spec)
    if not raw:
        raise EmbedError(f"condition {spec!r} needs a local model folder: vlm:DIR; {HOWTO}")
    if "://" in raw or raw.startswith("hf:"):
        raise EmbedError(f"vlm:{raw}: not a local folder; nothing is downloaded: {HOWTO}")
    path = Path(raw).expanduser()
    if not path.is_dir():
        hub = "/" in raw and not raw.startswith((".", "/", "~")) and len(Path(raw).parts) == 2
        what = " (it looks like a Hugging Face hub id; hub ids are never fetched)" if hub else ""
        raise EmbedError(f"vlm:{raw}: no such local folder{what}; nothing is downloaded: {HOWTO}")
    if (path / "snapshots").is_dir():   # a Hugging Face cache folder: models--ORG--NAME
        ref = path / "refs" / "main"
        snaps = [path / "snapshots" / ref.read_text().strip()] if ref.is_file() else \
            sorted(p for p in (path / "snapshots").iterdir() if (p / "config.json").is_file())
        if len(snaps) != 1 or not snaps[0].is_dir():
            raise EmbedError(f"vlm:{path}: a Hugging Face cache folder without one snapshot to use "
                             f"(found {len(snaps)}); pass the snapshot folder itself")
        path = snaps[0]
    if not (path / "config.json").is_file():
        raise EmbedError(f"vlm:{path}: not a model folder (no config.json); {HOWTO}")
    return path.resolve()


def _sha256_files(paths: list[Path]) -> str:
    """Over each file's name and bytes, in order: which processor file holds what matters too."""
    h = hashlib.sha256()
    for p in paths:
        h.update(p.name.encode())
        with open(p, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()


def _model_class(config, path: Path, trust_remote_code: bool):
    """(class, extra from_pretrained kwargs): custom code (auto_map) if trusted, else the named or auto class."""
    import transformers

    arch = (getattr(config, "architectures", None) or [None])[0]
    auto_map = getattr(config, "auto_map", None) or {}
    if auto_map and trust_remote_code:
        for name in ("AutoModelForImageTextToText", "AutoModelForVision2Seq", "AutoModelForCausalLM", "AutoModel"):
            if name in auto_map and hasattr(transformers, name):
                return getattr(transformers, name), {"trust_remote_code": True}
    if arch and hasattr(transformers, arch):
        return getattr(transformers, arch), {}
    if auto_map:
        raise EmbedError(f"vlm:{path}: the model's class ({arch or 'auto_map'}) is custom code in the folder; "
                         f"pass --trust-remote-code (trust_remote_code = true) to run it")
    for name in ("AutoModelForImageTextToText", "AutoModelForVision2Seq"):
        auto = getattr(transformers, name, None)
        if auto is not None and type(config) in auto._model_mapping:
            return auto, {}
    raise EmbedError(f"vlm:{path}: no transformers class for model_type {config.model_type!r} (architectures "
                     f"{getattr(config, 'architectures', None)}); transformers {transformers.__version__} may be "
                     f"too old, or the model needs --trust-remote-code")


def _decoder_layers(model, n_layers: int):
    """The language model's decoder layers (a ModuleList of n_layers), or None if they cannot be told apart."""
    get = getattr(model, "get_decoder", None)
    with contextlib.suppress(Exception):
        layers = getattr(get(), "layers", None) if get else None
        if isinstance(layers, torch.nn.ModuleList) and len(layers) == n_layers:
            return layers
    found = [(name, m) for name, m in model.named_modules()
             if isinstance(m, torch.nn.ModuleList) and len(m) == n_layers and name.rsplit(".", 1)[-1] in ("layers", "h")
             and not any(w in name for w in ("vision", "visual", "image", "encoder"))]
    return found[0][1] if len(found) == 1 else None


class VLMEmbedder:
    """A frozen VLM with its processor: (frames, instruction) -> the token states of one layer."""

    name = "vlm"

    def __init__(self, spec: str, layer: int | None = None, device: str = "cpu", trust_remote_code: bool = False,
                 batch_size: int = 8):
        from transformers import AutoConfig, AutoProcessor

        if device.startswith("cuda") and not torch.cuda.is_available():
            raise EmbedError(f"--device {device}: CUDA is not available on this machine")
        if batch_size < 1:
            raise EmbedError(f"the VLM's batch size must be at least 1, got {batch_size}")
        path = _local_folder(spec)
        weights = sorted(path.glob("*.safetensors")) or sorted(path.glob("pytorch_model*.bin"))
        if not weights:
            raise EmbedError(f"vlm:{path}: config.json but no weights (*.safetensors or pytorch_model*.bin); {HOWTO}")
        remote = {"trust_remote_code": True} if trust_remote_code else {}
        try:
            with quiet_loading():
                config = AutoConfig.from_pretrained(path, local_files_only=True, **remote)
                self.processor = AutoProcessor.from_pretrained(path, local_files_only=True, **remote)
        except (OSError, ValueError, KeyError, AttributeError, ImportError) as e:
            raise EmbedError(f"vlm:{path}: cannot load its config and processor: {str(e).splitlines()[0]}") from e
        tokenizer = getattr(self.processor, "tokenizer", None)
        if tokenizer is None or not hasattr(self.processor, "image_processor"):
            raise EmbedError(f"vlm:{path}: its processor ({type(self.processor).__name__}) has no tokenizer and "
                             f"image processor: not a vision-language model")
        tokenizer.padding_side = "right"   # real tokens first: a sample's states do not depend on its batch
        cls, extra = _model_class(config, path, trust_remote_code)
        try:
            with quiet_loading():
                model, info = cls.from_pretrained(path, local_files_only=True, output_loading_info=True,
                                                  dtype=torch.float32, **extra)
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise EmbedError(f"vlm:{path}: cannot load as {cls.__name__}: {str(e).splitlines()[0]}") from e
        if info["missing_keys"]:
            missing = sorted(info["missing_keys"])
            raise EmbedError(f"vlm:{path}: the weights lack {len(missing)} tensors of {cls.__name__} "
                             f"(e.g. {missing[0]}); they would be random")
        self.model = model.to(device).eval().requires_grad_(False)
        self.device, self.batch_size, self.path = torch.device(device), batch_size, path
        self.architecture = type(model).__name__
        text = config.get_text_config() if hasattr(config, "get_text_config") else config
        self.n_layers, self.dim = int(text.num_hidden_layers), int(text.hidden_size)
        want = self.n_layers // 2 if layer is None else int(layer)
        self.layer = want + self.n_layers + 1 if want < 0 else want
        if not 1 <= self.layer <= self.n_layers:
            raise EmbedError(f"vlm:{path}: layer {layer} is outside the language model's 1..{self.n_layers} "
                             f"(negative counts from the end)")
        self.layers = _decoder_layers(self.model, self.n_layers)
        self.image_token = getattr(self.processor, "image_token", None)
        self.image_token_id = getattr(self.processor, "image_token_id", None)
        if self.image_token_id is None and self.image_token is not None:
            self.image_token_id = tokenizer.convert_tokens_to_ids(self.image_token)
        self.template = getattr(self.processor, "chat_template", None)
        if not self.template and not self.image_token:
            raise EmbedError(f"vlm:{path}: its processor has neither a chat template nor an image token: "
                             f"cannot tell where the images go in the prompt")
        accepted = inspect.signature(self.model.forward).parameters
        self._use_cache = {"use_cache": False} if "use_cache" in accepted else {}
        self.weights_sha256 = _files_sha256(weights)   # as the frame towers': the weight files' bytes in order
        self.processor_sha256 = _sha256_files([path / n for n in PROCESSOR_FILES if (path / n).is_file()])
        self.trust_remote_code = bool(trust_remote_code)

    # -- what the tokens are -------------------------------------------------------------------------

    def prompt(self, n_images: int, instruction: str) -> str:
        if self.template:
            content = [{"type": "image"} for _ in range(n_images)] + [{"type": "text", "text": instruction}]
            return self.processor.apply_chat_template([{"role": "user", "content": content}],
                                                      add_generation_prompt=True, tokenize=False)
        return PLAIN_PROMPT.format(images=self.image_token * n_images, instruction=instruction)

    def prompt_format(self) -> dict:
        if self.template:
            return {"format": "chat_template", "add_generation_prompt": True,
                    "template_sha256": hashlib.sha256(self.template.encode()).hexdigest()}
        return {"format": "plain", "text": PLAIN_PROMPT, "image_token": self.image_token}

    def _inputs(self, observations: list[tuple[list[np.ndarray], str]]):
        texts = [self.prompt(len(images), instruction) for images, instruction in observations]
        images = [[np.ascontiguousarray(im) for im in imgs] for imgs, _ in observations]
        try:
            return self.processor(text=texts, images=images, padding=True, return_tensors="pt")
        except (ValueError, TypeError, KeyError, IndexError) as e:
            raise EmbedError(f"vlm:{self.path}: the processor refused the prompt {texts[0]!r} with "
                             f"{len(images[0])} images: {str(e).splitlines()[0]}") from e

    def count_tokens(self, image_sizes: list[tuple[int, int]], instruction: str) -> int:
        """The prompt's length in tokens for frames of these (h, w) sizes: the processor only, no model."""
        frames = [np.zeros((int(h), int(w), 3), np.uint8) for h, w in image_sizes]
        return int(self._inputs([(frames, instruction)])["attention_mask"][0].sum())

    def image_tokens(self, size: tuple[int, int]) -> int:
        """Image tokens one frame of size (h, w) becomes (counted by the image token's id)."""
        ids = self._inputs([([np.zeros((int(size[0]), int(size[1]), 3), np.uint8)], "")])["input_ids"][0]
        return int((ids == self.image_token_id).sum()) if self.image_token_id is not None else -1

    def provenance(self) -> dict:
        ip = self.processor.image_processor
        settings = json.loads(json.dumps(ip.to_dict(), default=str))
        return {"backend": "vlm", "model": str(self.path), "architecture": self.architecture,
                "model_type": self.model.config.model_type, "weights_sha256": self.weights_sha256,
                "processor_sha256": self.processor_sha256, "layer": self.layer, "layers": self.n_layers,
                "dim": self.dim, "dtype": "float16", "readout": "layer hook" if self.layers is not None
                else "hidden_states", "prompt": self.prompt_format(), "image_processor": settings,
                "trust_remote_code": self.trust_remote_code, "tool_version": dustdata.__version__}

    # -- running it ------------------------------------------------------------------------------------

    def _forward(self, enc) -> torch.Tensor:
        enc = {k: (v.to(self.device) if torch.is_tensor(v) else v) for k, v in enc.items()}
        if self.layers is None:
            out = self.model(**enc, output_hidden_states=True, **self._use_cache)
            return out.hidden_states[self.layer]
        got = {}

        def hook(_module, _args, output):
            got["h"] = output[0] if isinstance(output, (tuple, list)) else output
            raise _Stop

        handle = self.layers[self.layer - 1].register_forward_hook(hook)
        try:
            self.model(**enc, **self._use_cache)
        except _Stop:
            pass
        finally:
            handle.remove()
        if "h" not in got:
            raise EmbedError(f"vlm:{self.path}: the forward pass never reached decoder layer {self.layer}")
        return got["h"]

    def embed(self, observations: list[tuple[list[np.ndarray], str]]) -> dict:
        """[(frames: uint8 RGB [H, W, 3] per camera, instruction)] -> {"tokens": float16 [B, L, D] (zero past
        each prompt's length), "mask": bool [B, L]}; L is the longest prompt, in batches of batch_size."""
        rows: list[np.ndarray] = []
        autocast = (torch.autocast("cuda", dtype=torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16)
                    if self.device.type == "cuda" else contextlib.nullcontext())
        for i in range(0, len(observations), self.batch_size):
            enc = self._inputs(observations[i:i + self.batch_size])
            mask = enc["attention_mask"].bool()
            with torch.inference_mode(), autocast:
                hidden = self._forward(enc).float().cpu().numpy()
            for h, m in zip(hidden, mask.numpy()):
                n = int(m.sum())
                if not m[:n].all():
                    raise EmbedError(f"vlm:{self.path}: the processor padded on the left; the real tokens must "
                                     f"come first")
                rows.append(h[:n].astype(np.float16))
        length = max((len(r) for r in rows), default=0)
        tokens = np.zeros((len(rows), length, self.dim), np.float16)
        mask = np.zeros((len(rows), length), bool)
        for i, r in enumerate(rows):
            tokens[i, :len(r)], mask[i, :len(r)] = r, True
        return {"tokens": tokens, "mask": mask}


def load_vlm(spec: str, layer: int | None = None, device: str = "cpu", trust_remote_code: bool = False,
             batch_size: int = 8) -> VLMEmbedder:
    """`vlm:DIR` (or DIR): a local checkpoint folder; anything else is refused, nothing is downloaded."""
    return VLMEmbedder(spec, layer=layer, device=device, trust_remote_code=trust_remote_code, batch_size=batch_size)


# -- the dataset pass -------------------------------------------------------------------------------------


def dataset_record(vlm: VLMEmbedder, manifest: dict, cameras: list[str]) -> dict:
    """The manifest's `condition` for this VLM over these cameras (its `tokens` filled in by the pass)."""
    sizes = manifest.get("image_size", {})
    return json.loads(json.dumps({**vlm.provenance(), "cameras": list(cameras), "member": MEMBER,
                                  "storage": "variable length, real tokens only (no mask member)",
                                  "image_tokens": {c: vlm.image_tokens(sizes[c]) for c in cameras if c in sizes},
                                  "tokens": 0}))


def max_tokens(vlm: VLMEmbedder, root: str | Path, cameras: list[str]) -> int:
    """The longest prompt of a dataset, from its instructions (episodes.parquet) and frame sizes: no model pass."""
    from dustdata.shards.manifest import load_manifest, read_episodes

    manifest = load_manifest(root)
    missing = [c for c in cameras if c not in manifest["image_size"]]
    if missing:
        raise EmbedError(f"{root}: no camera {missing[0]!r} for the VLM condition (it has "
                         f"{', '.join(manifest['cameras'])})")
    sizes = [manifest["image_size"][c] for c in cameras]
    texts = sorted({r["instruction"] or "" for r in read_episodes(root)
                    if not str(r.get("status", "ok")).startswith("failed")})
    return max((vlm.count_tokens(sizes, t) for t in texts or [""]), default=1)


def embed_condition(dataset, out, spec: str, *, layer: int | None = None, cameras: list[str] | None = None,
                    trust_remote_code: bool = False, batch_size: int = 8, device: str = "cpu",
                    frames: dict | None = None) -> dict:
    """Write `dataset` again into `out` with `{key}.cond.npy` per sample and the manifest's `condition`.

    A dataset without frame embeddings is embedded first (run.embed with `frames`, e.g. {"embedder":
    "tiny"}, into OUT.frames.tmp, removed afterwards): the world-model target stays the frame tower's.
    An `out` that already holds this very condition is left as it is; one with another is refused.
    """
    from dustdata.samples import MemberError, decode_jpeg, encode_npy
    from dustdata.shards.manifest import MANIFEST, DatasetError, load_manifest
    from dustdata.shards.rewrite import add_members

    src, out = Path(dataset), Path(out)
    manifest = load_manifest(src)
    cams = list(cameras) if cameras else list(manifest["cameras"])
    for cam in cams:
        if cam not in manifest["cameras"]:
            raise EmbedError(f"{src}: no camera {cam!r} in this dataset (it has {', '.join(manifest['cameras'])})")
    vlm = load_vlm(spec, layer=layer, device=device, trust_remote_code=trust_remote_code, batch_size=batch_size)
    record = dataset_record(vlm, manifest, cams)
    if (out / MANIFEST).is_file():
        have = load_manifest(out).get("condition")
        if have and match_key(have) == match_key(record):
            log.info("%s: already holds this VLM condition; nothing to do", out)
            return load_manifest(out)
        raise EmbedError(f"{out}: already holds a dataset; remove it or choose another folder")
    staging = None
    if manifest["embedder"] is None:
        if frames is None:
            raise EmbedError(f"{src}: has no frame embeddings (the world-model target); run `dustdata embed {src} "
                             f"-o EMB` first")
        from dustdata.embed.run import embed

        staging = out.with_name(out.name + ".frames.tmp")
        embed(src, staging, **{"cameras": cameras, **frames})
        src = staging

    def members(samples: list[tuple[str, dict[str, bytes]]]) -> list[dict[str, bytes]]:
        obs = []
        for key, m in samples:
            imgs = []
            for cam in cams:
                if f"{cam}.jpg" not in m:
                    raise EmbedError(f"{src}: key {key}: member {cam}.jpg missing")
                try:
                    imgs.append(decode_jpeg(m[f"{cam}.jpg"]))
                except MemberError as exc:
                    raise EmbedError(f"{src}: key {key}: member {cam}.jpg: {exc}") from None
            obs.append((imgs, m.get("instruction.txt", b"").decode()))
        got = vlm.embed(obs)
        lengths = got["mask"].sum(1)
        # add_members writes manifest_update after the last shard: the largest count lands in the manifest
        record["tokens"] = max(record["tokens"], int(lengths.max(initial=0)))
        return [{MEMBER: encode_npy(np.ascontiguousarray(t[:n]))} for t, n in zip(got["tokens"], lengths)]

    try:
        new = add_members(src, out, members, manifest_update={"condition": record},
                          desc=f"VLM condition ({vlm.architecture}, layer {vlm.layer})")
    except DatasetError as exc:
        raise EmbedError(str(exc)) from None
    if staging is not None:
        shutil.rmtree(staging, ignore_errors=True)
    return new
