"""Bad input to the GPU backbones fails in ``check()`` (before any work) naming the key or file;
these need no upstream package."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch
from hydra.utils import instantiate

from stages.backbones.gpu import Sam3dSpec, TrellisSpec
from stages.backbones.trellis.backbone import DECODER, FLOW
from stages.backbones.upstream import UpstreamMissing, check_targets, import_upstream
from tests.conftest import compose_config

SAM3D_FILES = ("pipeline.yaml", "ss_generator.yaml", "ss_generator.ckpt", "ss_decoder.yaml", "ss_decoder.ckpt")
TRELLIS_FILES = ("pipeline.json", f"{FLOW}.json", f"{FLOW}.safetensors", f"{DECODER}.json", f"{DECODER}.safetensors")


def _folder(root: Path, files: tuple[str, ...]) -> Path:
    for name in files:
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_bytes(name.encode())
    return root


def _spec(cls, folder: Path | None, **kw):
    return cls(weights=None if folder is None else str(folder), device="cpu", dtype="float32", **kw)


@pytest.mark.parametrize("cls", [Sam3dSpec, TrellisSpec])
def test_configs_compose_to_the_specs(cls):
    spec = instantiate(compose_config([f"backbone={cls().name}"]).backbone)
    assert type(spec) is cls and (spec.device, spec.dtype, spec.grid_resolution) == ("cuda", "float16", 64)


@pytest.mark.parametrize("cls", [Sam3dSpec, TrellisSpec])
def test_unset_and_missing_folder_name_the_key(cls, tmp_path):
    with pytest.raises(ValueError, match=r"backbone\.weights is not set"):
        _spec(cls, None).check()
    with pytest.raises(FileNotFoundError, match=r"backbone\.weights=.*nowhere: no such folder"):
        _spec(cls, tmp_path / "nowhere").check()


@pytest.mark.parametrize("cls,files", [(Sam3dSpec, SAM3D_FILES), (TrellisSpec, TRELLIS_FILES)])
def test_incomplete_folder_names_the_missing_file(cls, files, tmp_path):
    folder = _folder(tmp_path, files[:2] + files[3:])
    with pytest.raises(FileNotFoundError, match=rf"incomplete: missing {files[2]} \("):
        _spec(cls, folder).check()


@pytest.mark.parametrize("cls,other,files", [(Sam3dSpec, "trellis", TRELLIS_FILES), (TrellisSpec, "sam3d", SAM3D_FILES)])
def test_the_other_backbones_folder_is_refused(cls, other, files, tmp_path):
    with pytest.raises(ValueError, match=rf"holds a {other} checkpoint folder.*use backbone={other}"):
        _spec(cls, _folder(tmp_path, files)).check()


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA device")
@pytest.mark.parametrize("cls", [Sam3dSpec, TrellisSpec])
def test_cuda_on_a_cpu_machine_names_the_key(cls):
    with pytest.raises(ValueError, match=r"backbone\.device='cuda' but torch sees no CUDA device"):
        cls(tiny_test_model=True, grid_resolution=32, attention_layer=1).check()


@pytest.mark.parametrize("cls", [Sam3dSpec, TrellisSpec])
def test_fp16_on_cpu_and_unknown_dtype_name_the_key(cls):
    with pytest.raises(ValueError, match=r"backbone\.dtype=float16 needs a CUDA device"):
        cls(device="cpu", dtype="float16", tiny_test_model=True).check()
    with pytest.raises(ValueError, match=r"backbone\.dtype='half': must be one of"):
        cls(device="cpu", dtype="half", tiny_test_model=True).check()


@pytest.mark.parametrize("cls", [Sam3dSpec, TrellisSpec])
def test_tiny_model_refuses_a_grid_or_layer_it_lacks(cls):
    with pytest.raises(ValueError, match=r"backbone\.grid_resolution=64 but the tiny test model decodes to 32"):
        cls(device="cpu", dtype="float32", tiny_test_model=True, attention_layer=1).check()
    with pytest.raises(ValueError, match=r"backbone\.attention_layer=9: the tiny test model has 2 layers"):
        cls(device="cpu", dtype="float32", tiny_test_model=True, grid_resolution=32).check()


def test_fingerprint_reads_content_and_precision(tmp_path):
    folder = _folder(tmp_path, SAM3D_FILES)
    first = _spec(Sam3dSpec, folder).weights_fingerprint()
    assert first != Sam3dSpec(weights=str(folder), dtype="bfloat16").weights_fingerprint()
    (folder / "ss_decoder.ckpt").write_bytes(b"retrained")
    assert _spec(Sam3dSpec, folder).weights_fingerprint() != first


def test_missing_upstream_package_says_what_to_install():
    with pytest.raises(UpstreamMissing, match=r"`obsguide_no_such_package` is not importable.*docs/gpu\.md"):
        import_upstream("obsguide_no_such_package", ["obsguide_no_such_package.models"])


def test_configs_with_foreign_targets_are_refused():
    config = {"module": {"backbone": {"_target_": "sam3d_objects.x.Y", "inner": [{"_target_": "os.system"}]}}}
    with pytest.raises(ValueError, match=r"ss_generator\.yaml: _target_ 'os\.system' is not under"):
        check_targets(config, ("sam3d_objects.", "torch."), "ss_generator.yaml")
