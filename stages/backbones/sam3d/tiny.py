"""The configs of SAM 3D's tiny test instance: the released checkpoint folder's configs
(``pipeline.yaml``, ``ss_generator.yaml``, ``ss_decoder.yaml``, ``ss_encoder.yaml``) with the
same structure and upstream classes at tiny sizes (latent 8^3 x 8, grid 32^3, 2 blocks of
width 64, a tiny random DINOv2 stand-in loaded through torch.hub). Tests only."""
from __future__ import annotations

from stages.backbones.upstream import TINY_HUB

MODELS = "sam3d_objects.model.backbone.tdfy_dit.models"
EMBEDDERS = "sam3d_objects.model.backbone.dit.embedder"
TRANSFORMS = "sam3d_objects.data.dataset.tdfy"
WIDTH, COND_WIDTH, LATENT, IMAGE = 64, 32, 8, 56
POSE_LATENTS = {"6drotation_normalized": 6, "translation": 3, "scale": 3, "translation_scale": 1}


def _dino() -> dict:
    return {"_target_": f"{EMBEDDERS}.dino.Dino", "repo_or_dir": str(TINY_HUB), "source": "local",
            "dino_model": "dinov2_tiny", "input_size": 28, "normalize_images": True}


def embedder() -> dict:
    """The condition embedder: image and mask through DINOv2, the pointmap through its patch embedder."""
    point = {"_target_": f"{EMBEDDERS}.pointmap.PointPatchEmbed", "embed_dim": COND_WIDTH, "input_size": 32,
             "patch_size": 8, "remap_output": "linear"}
    return {"_target_": f"{EMBEDDERS}.embedder_fuser.EmbedderFuser",
            "embedder_list": [[_dino(), [["image", "cropped"], ["rgb_image", "full"]]],
                              [_dino(), [["mask", "cropped"], ["rgb_image_mask", "full"]]],
                              [point, [["pointmap", "cropped"], ["rgb_pointmap", "full"]]]],
            "drop_modalities_weight": [[["pointmap", "rgb_pointmap"], 1.0]], "dropout_prob": 0.1,
            "force_drop_modalities": None, "freeze": True, "projection_net_hidden_dim_multiplier": 2.0,
            "use_pos_embedding": "learned"}


def _latent(channels: int, pos_embedder: dict) -> dict:
    return {"_target_": f"{MODELS}.mm_latent.Latent", "in_channels": channels, "model_channels": WIDTH,
            "pos_embedder": pos_embedder}


def flow() -> dict:
    """The multi-modal flow transformer (shape plus the four pose latents sharing one stream)."""
    mapping = {"shape": _latent(8, {"_target_": f"{MODELS}.mm_latent.ShapePositionEmbedder", "model_channels": WIDTH,
                                    "resolution": LATENT, "patch_size": 1})}
    for name, channels in POSE_LATENTS.items():
        mapping[name] = _latent(channels, {"_target_": f"{MODELS}.mm_latent.LearntPositionEmbedder",
                                           "model_channels": WIDTH, "token_len": 1})
    return {"_target_": f"{MODELS}.mot_sparse_structure_flow.SparseStructureFlowTdfyWrapper",
            "cond_channels": COND_WIDTH, "condition_embedder": None, "force_zeros_cond": True,
            "freeze_shared_parameters": True, "in_channels": 8, "is_shortcut_model": True,
            "latent_mapping": mapping, "latent_share_transformer": {"6drotation_normalized": list(POSE_LATENTS)},
            "mlp_ratio": 2, "model_channels": WIDTH, "num_blocks": 2, "num_heads": 2, "out_channels": 8,
            "patch_size": 1, "pe_mode": "ape", "qk_rms_norm": True, "resolution": LATENT, "use_checkpoint": False,
            "use_fp16": False}


def generator() -> dict:
    """The shortcut flow-matching generator around the CFG wrapper (release sampler values)."""
    cfg = {"_target_": "sam3d_objects.model.backbone.generator.classifier_free_guidance."
                       "ClassifierFreeGuidanceWithExternalUnconditionalProbability",
           "backbone": flow(), "interval": [0, 500], "p_unconditional": 0.1, "strength": 7.0,
           "unconditional_handling": "add_flag"}
    return {"_target_": "sam3d_objects.model.backbone.generator.shortcut.model.ShortCut", "batch_mode": True,
            "cfg_modalities": ["shape"], "inference_steps": 25, "no_shortcut": True, "rescale_t": 3,
            "reverse_fn": cfg, "sigma_min": 0.0, "time_scale": 1000.0}


def _vae(kind: str, channels: list[int], io: str) -> dict:
    return {"_target_": f"{MODELS}.sparse_structure_vae.SparseStructure{kind}TdfyWrapper", io: 1,
            "latent_channels": 8, "num_res_blocks": 1, "num_res_blocks_middle": 1, "channels": channels}


def preprocessor() -> dict:
    """pipeline.yaml's stage-1 preprocessor (crop around the mask, pad to square, resize)."""
    def resize(nearest: bool) -> dict:
        steps = [{"_partial_": True, "_target_": f"{TRANSFORMS}.img_processing.pad_to_square_centered"},
                 {"_target_": "torchvision.transforms.Resize", "size": IMAGE, **({"interpolation": 0} if nearest else {})}]
        return {"_target_": "torchvision.transforms.Compose", "transforms": steps}

    joint = [{"_partial_": True, "_target_": f"{TRANSFORMS}.img_and_mask_transforms.resize_all_to_same_size"},
             {"_partial_": True, "_target_": f"{TRANSFORMS}.img_and_mask_transforms.crop_around_mask_with_padding",
              "box_size_factor": 1.2, "padding_factor": 0.0}]
    return {"_target_": f"{TRANSFORMS}.preprocessor.PreProcessor", "img_mask_joint_transform": [],
            "img_mask_pointmap_joint_transform": joint, "img_transform": resize(False), "mask_transform": resize(True),
            "pointmap_transform": resize(True), "normalize_pointmap": True,
            "pointmap_normalizer": {"_target_": f"{TRANSFORMS}.img_and_mask_transforms.ObjectCentricSSI",
                                    "allow_scale_and_shift_override": True, "use_scene_scale": True}}


def configs() -> dict[str, dict]:
    """Every config file of the tiny checkpoint folder, keyed by file stem."""
    return {"pipeline": {"ss_preprocessor": preprocessor(), "dtype": "float32"},
            "ss_generator": {"module": {"condition_embedder": {"backbone": embedder()},
                                        "generator": {"backbone": generator()}}},
            "ss_decoder": _vae("Decoder", [16, 8, 8], "out_channels"),
            "ss_encoder": _vae("Encoder", [8, 8, 16], "in_channels")}
