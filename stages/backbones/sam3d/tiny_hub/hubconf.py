"""torch.hub entry point of the tiny DINOv2 stand-in that the adapters' test instances load
(``torch.hub.load(<this folder>, "dinov2_tiny", source="local")``, as the real adapters load
``facebookresearch/dinov2``): a one-block timm ViT with random weights behind the interface
DINOv2's hub models have (``embed_dim``, ``patch_embed``, ``num_register_tokens``,
``forward_features`` returning the class, register and patch tokens and ``x_prenorm``)."""
from __future__ import annotations

import torch
from torch import nn

dependencies = ["torch", "timm"]


class TinyDinov2(nn.Module):
    """DINOv2's hub-model interface over a tiny random ViT (tests only)."""

    def __init__(self, img_size: int = 28, patch_size: int = 14, embed_dim: int = 32, depth: int = 1,
                 num_heads: int = 2, num_register_tokens: int = 2):
        super().__init__()
        from timm.models.vision_transformer import VisionTransformer

        self.vit = VisionTransformer(img_size=img_size, patch_size=patch_size, embed_dim=embed_dim, depth=depth,
                                     num_heads=num_heads, reg_tokens=num_register_tokens, num_classes=0,
                                     global_pool="", final_norm=False)
        self.norm = nn.LayerNorm(embed_dim, eps=1e-6)
        self.embed_dim, self.patch_embed, self.num_register_tokens = embed_dim, self.vit.patch_embed, num_register_tokens

    def forward_features(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """Tokens in DINOv2's order (class, registers, patches), normalised and before the norm."""
        prenorm = self.vit.forward_features(x)
        normed = self.norm(prenorm)
        first_patch = 1 + self.num_register_tokens
        return {"x_norm_clstoken": normed[:, 0], "x_norm_regtokens": normed[:, 1:first_patch],
                "x_norm_patchtokens": normed[:, first_patch:], "x_prenorm": prenorm}

    def forward(self, x: torch.Tensor, is_training: bool = False) -> dict[str, torch.Tensor] | torch.Tensor:
        """The feature dict with ``is_training`` (as DINOv2), else the class token."""
        features = self.forward_features(x)
        return features if is_training else features["x_norm_clstoken"]


def dinov2_tiny(pretrained: bool = False, **kwargs: int) -> TinyDinov2:
    """The tiny random DINOv2 stand-in (it has no pretrained weights)."""
    if pretrained:
        raise ValueError("the tiny test DINOv2 has no pretrained weights")
    return TinyDinov2(**kwargs)
