"""Tiny random-weight vision-language models, saved with save_pretrained: nothing is downloaded.

    save_tiny_vlm(tmp / "llava", "llava")          # CLIP vision tower + Llama LLM, plain prompt (no chat template)
    save_tiny_vlm(tmp / "idefics3", "idefics3")    # SigLIP + pixel shuffle + Llama (SmolVLM's), a chat template

The tokenizer is a `tokenizers` WordLevel model over a small vocabulary (the synthetic and DustBench
instruction words, each architecture's special tokens), built here and wrapped in
PreTrainedTokenizerFast; the image processors are the PIL ones (this environment has no torchvision,
which the fast image processors and every video processor need: Qwen2-VL and SmolVLM2 processors
cannot be built without it).
"""
from __future__ import annotations

from pathlib import Path

WORDS = ("pick up the cube and place it in bowl push red block to left open drawer stack green on blue "
         "press button close put into zone yellow right a of").split()
# SmolVLM's chat template, as its processor ships it (one user turn; images then text).
IDEFICS3_TEMPLATE = ("<|im_start|>{% for message in messages %}{{message['role'] | capitalize}}"
                     "{% if message['content'][0]['type'] == 'image' %}{{':'}}{% else %}{{': '}}{% endif %}"
                     "{% for line in message['content'] %}{% if line['type'] == 'text' %}{{line['text']}}"
                     "{% elif line['type'] == 'image' %}{{ '<image>' }}{% endif %}{% endfor %}<end_of_utterance>\n"
                     "{% endfor %}{% if add_generation_prompt %}{{ 'Assistant:' }}{% endif %}")
ARCHITECTURES = ("llava", "idefics3")


def tokenizer(special: list[str]):
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    words = list(dict.fromkeys(["[UNK]", "<pad>", *special, *WORDS, "User:", "Assistant:"]))
    tok = Tokenizer(models.WordLevel({w: i for i, w in enumerate(words)}, unk_token="[UNK]"))
    tok.pre_tokenizer = pre_tokenizers.WhitespaceSplit()
    tok.add_special_tokens(list(special))
    return PreTrainedTokenizerFast(tokenizer_object=tok, unk_token="[UNK]", pad_token="<pad>"), len(words)


def save_tiny_vlm(out: Path, arch: str, *, text_width: int = 48, text_layers: int = 4, vision_width: int = 32,
                  vision_layers: int = 2, image_size: int = 32, patch: int = 8, seed: int = 0) -> Path:
    """A random-weight `arch` VLM (model + processor) in `out`; the same arguments give the same weights."""
    import torch

    out = Path(out)
    text = dict(model_type="llama", hidden_size=text_width, intermediate_size=2 * text_width,
                num_hidden_layers=text_layers, num_attention_heads=max(1, text_width // 16), num_key_value_heads=1,
                max_position_embeddings=1024)
    vision = dict(hidden_size=vision_width, intermediate_size=2 * vision_width, num_hidden_layers=vision_layers,
                  num_attention_heads=max(1, vision_width // 16), image_size=image_size, patch_size=patch)
    if arch == "llava":
        from transformers import LlavaConfig, LlavaForConditionalGeneration, LlavaProcessor
        from transformers.models.llava.image_processing_pil_llava import LlavaImageProcessorPil

        tok, vocab = tokenizer(["<image>"])
        processor = LlavaProcessor(
            image_processor=LlavaImageProcessorPil(size={"shortest_edge": image_size},
                                                   crop_size={"height": image_size, "width": image_size}),
            tokenizer=tok, patch_size=patch, vision_feature_select_strategy="default", image_token="<image>",
            num_additional_image_tokens=1)
        config = LlavaConfig(vision_config=dict(vision, model_type="clip_vision_model"),
                             text_config=dict(text, vocab_size=vocab),
                             image_token_id=tok.convert_tokens_to_ids("<image>"),
                             vision_feature_layer=-2, vision_feature_select_strategy="default")
        cls = LlavaForConditionalGeneration
    elif arch == "idefics3":
        from transformers import Idefics3Config, Idefics3ForConditionalGeneration, Idefics3Processor
        from transformers.models.idefics3.image_processing_pil_idefics3 import Idefics3ImageProcessorPil

        special = ["<fake_token_around_image>", "<image>", "<end_of_utterance>", "<global-img>", "<|im_start|>",
                   *(f"<row_{i + 1}_col_{j + 1}>" for i in range(6) for j in range(6))]
        tok, vocab = tokenizer(special)
        scale = 2
        processor = Idefics3Processor(
            image_processor=Idefics3ImageProcessorPil(do_image_splitting=False, size={"longest_edge": image_size},
                                                      max_image_size={"longest_edge": image_size}),
            tokenizer=tok, image_seq_len=(image_size // patch) ** 2 // scale ** 2, chat_template=IDEFICS3_TEMPLATE)
        config = Idefics3Config(vision_config=vision, text_config=dict(text, vocab_size=vocab, pad_token_id=1),
                                image_token_id=tok.convert_tokens_to_ids("<image>"), scale_factor=scale, pad_token_id=1)
        cls = Idefics3ForConditionalGeneration
    else:
        raise ValueError(f"arch must be one of {ARCHITECTURES}, got {arch!r}")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = cls(config)
    from dustdata.embed import quiet_loading

    with quiet_loading():
        model.save_pretrained(out)
        processor.save_pretrained(out)
    return out
