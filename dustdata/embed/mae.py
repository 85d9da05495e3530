"""The masked autoencoder `dustdata tower fit` trains (MAE, He et al. 2022): a SigLIP vision tower as the
encoder over the visible patches, and a light transformer decoder, discarded after the fit, that
predicts the pixels (normalized per patch) of the masked ones."""
from __future__ import annotations

import torch
import torch.nn.functional as F

from dustdata.embed import EmbedError
from dustdata.embed.tower import FitConfig

GRID = 16           # patches a side: what VisionEmbedder pools 2x2 to 64 tokens


class MaskedAutoencoder(torch.nn.Module):
    """A SigLIP vision tower as the MAE encoder, and a light decoder that is thrown away after the fit."""

    def __init__(self, cfg: FitConfig, image_size: int):
        super().__init__()
        from transformers import SiglipVisionConfig, SiglipVisionModel

        if image_size % GRID:
            raise EmbedError(f"frames of {image_size} px do not split into {GRID}x{GRID} patches; convert with "
                             f"--resize to a multiple of {GRID}")
        self.patch = image_size // GRID
        self.tower = SiglipVisionModel(SiglipVisionConfig(
            hidden_size=cfg.hidden, intermediate_size=4 * cfg.hidden, num_hidden_layers=cfg.layers,
            num_attention_heads=cfg.heads, image_size=image_size, patch_size=self.patch, vision_use_head=False))
        d = cfg.decoder_hidden
        self.to_decoder = torch.nn.Linear(cfg.hidden, d)
        self.mask_token = torch.nn.Parameter(torch.zeros(1, 1, d))
        self.decoder_pos = torch.nn.Parameter(0.02 * torch.randn(1, GRID * GRID, d))
        layer = torch.nn.TransformerEncoderLayer(d, max(1, d // 32), 4 * d, dropout=0.0, activation="gelu",
                                                 batch_first=True, norm_first=True)
        self.decoder = torch.nn.TransformerEncoder(layer, cfg.decoder_layers, enable_nested_tensor=False)
        self.to_pixels = torch.nn.Linear(d, self.patch * self.patch * 3)
        self.mask_ratio = cfg.mask_ratio

    def patches(self, pixels: torch.Tensor) -> torch.Tensor:
        """[B, 3, S, S] -> [B, GRID*GRID, p*p*3], row-major like the tower's patch embedding."""
        b, p = pixels.shape[0], self.patch
        return pixels.reshape(b, 3, GRID, p, GRID, p).permute(0, 2, 4, 3, 5, 1).reshape(b, GRID * GRID, -1)

    def loss(self, pixels: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        vm = getattr(self.tower, "vision_model", self.tower)
        tokens = vm.embeddings(pixels)                                  # [B, N, D], positions added
        b, n, _ = tokens.shape
        keep = max(1, round(n * (1 - self.mask_ratio)))
        order = torch.rand(b, n, generator=generator).argsort(1)
        visible, hidden = order[:, :keep], order[:, keep:]
        x = torch.gather(tokens, 1, visible[..., None].expand(-1, -1, tokens.shape[-1]))
        x = vm.post_layernorm(vm.encoder(inputs_embeds=x).last_hidden_state)
        full = self.mask_token.expand(b, n, -1).clone()
        full.scatter_(1, visible[..., None].expand(-1, -1, full.shape[-1]), self.to_decoder(x))
        pred = self.to_pixels(self.decoder(full + self.decoder_pos))
        target = self.patches(pixels)
        target = (target - target.mean(-1, keepdim=True)) / (target.var(-1, keepdim=True) + 1e-6).sqrt()
        idx = hidden[..., None].expand(-1, -1, pred.shape[-1])
        return F.mse_loss(torch.gather(pred, 1, idx), torch.gather(target, 1, idx))
