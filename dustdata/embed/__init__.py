"""Frozen encoders for precomputed embeddings: a vision tower for frames, MiniLM for instructions.

`load_vision(spec)` gives a VisionEmbedder (uint8 RGB frames -> patch tokens, pooled 2x2 to 64
tokens, the world-model target); `load_text()` gives a TextEmbedder (instructions -> token
states and a sentence vector); `load_vlm("vlm:DIR")` a VLMEmbedder (frames + instruction -> one LLM
layer's token states, the `vlm` condition). All load only from local files: nothing is ever downloaded.
"""
from __future__ import annotations

import contextlib


class EmbedError(ValueError):
    """An encoder cannot be loaded or used; one line naming the spec, directory or file."""


@contextlib.contextmanager
def quiet_loading():
    """Silence transformers' loading bar and unused-weight notes (a SiglipModel's text tower is expected)."""
    import transformers

    verbosity, bar = transformers.logging.get_verbosity(), transformers.logging.is_progress_bar_enabled()
    transformers.logging.set_verbosity_error()
    transformers.logging.disable_progress_bar()
    try:
        yield
    finally:
        transformers.logging.set_verbosity(verbosity)
        if bar:
            transformers.logging.enable_progress_bar()


_LAZY = {"VisionEmbedder": "vision", "load_vision": "vision", "pool2x2": "vision",
         "TextEmbedder": "text", "load_text": "text", "VLMEmbedder": "vlm", "load_vlm": "vlm"}


def __getattr__(name: str):
    # torch and transformers load only when an encoder is asked for, not for every `dustdata` verb.
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f"dustdata.embed.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["EmbedError", "VisionEmbedder", "TextEmbedder", "VLMEmbedder", "load_vision", "load_text", "load_vlm",
           "pool2x2"]
