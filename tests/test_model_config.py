"""Configs as data, exact parameter counts, and the released key map checked against the released model's keys."""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import pytest
import torch

from fp3.model import FP3Model, ModelConfig, count_parameters, get_config
from fp3.model.config import ConfigError

pytestmark = pytest.mark.usefixtures("one_torch_thread")


#: Every key and shape of the released checkpoint, read by building the released model (copied from the
#: project's shared/reference/ so the test never depends on a folder outside the repository).
REF = Path(__file__).resolve().parent / "data"


def _tsv(name: str) -> dict[str, tuple[int, ...]]:
    path = REF / name
    out = {}
    with path.open() as f:
        for row in csv.DictReader(f, delimiter="\t"):
            shape = () if row["shape"] == "scalar" else tuple(int(x) for x in row["shape"].split("x"))
            out[row["key"]] = shape
    return out


@pytest.fixture(scope="module")
def large_meta() -> FP3Model:
    with torch.device("meta"):
        return FP3Model(get_config("large"))


def test_large_has_exactly_the_released_parameter_count(large_meta):
    counts = count_parameters(large_meta)
    assert counts["total"] == 1_302_338_186
    # the hand count of the reference notes, component by component
    assert counts["point_encoder[wrist]"] == counts["point_encoder[third_person]"] == 304_671_552
    assert counts["fusion encoder"] == 226_585_600
    assert counts["decoder"] == 453_256_192
    assert counts["obs glue (state_emb, camera_emb, lang_emb)"] == 2_628_608


def test_large_keys_and_shapes_equal_the_released_state_dict(large_meta):
    from fp3.model.release_layout import to_release

    released = _tsv("fp3-release-state-dict.tsv")
    ours = {k: tuple(v.shape) for k, v in to_release(large_meta).items()}
    assert set(ours) == set(released), (
        sorted(set(ours) - set(released))[:5],
        sorted(set(released) - set(ours))[:5],
    )
    assert ours == released
    n_params = sum(
        torch.Size(s).numel() for k, s in released.items() if "running_" not in k and "num_batches" not in k
    )
    assert n_params == 1_302_338_186


def test_lora_layout_merges_back_to_the_released_keys():
    from fp3.model.release_layout import merge_lora

    lora = _tsv("fp3-release-lora-keys.tsv")
    plain = _tsv("fp3-release-state-dict.tsv")
    sd = {k: torch.empty(s, device="meta") for k, s in lora.items()}
    merged = merge_lora(sd)
    assert {k: tuple(v.shape) for k, v in merged.items()} == plain


def test_base_is_about_365m_and_tiny_is_small():
    with torch.device("meta"):
        base = count_parameters(FP3Model(get_config("base")))["total"]
        tiny = count_parameters(FP3Model(get_config("tiny")))["total"]
    assert base == 366_360_074
    assert abs(base - 365e6) / 365e6 < 0.01
    assert tiny < 5_000_000


def test_config_round_trips_through_json_and_rejects_unknown_fields():
    for name in ("large", "base", "tiny"):
        cfg = get_config(name)
        back = ModelConfig.from_json(cfg.to_json())
        assert back == cfg
        assert isinstance(back.point_encoder.pointnet_dims, tuple)
    bad = get_config("tiny").to_dict()
    bad["n_layerz"] = 3
    with pytest.raises(ConfigError, match="n_layerz"):
        ModelConfig.from_dict(bad)
    with pytest.raises(ConfigError, match="divisible"):
        dataclasses.replace(get_config("tiny"), n_heads=3)
    with pytest.raises(ConfigError, match="unknown model config"):
        get_config("huge")


def test_release_defaults_are_the_released_values():
    cfg = get_config("large")
    assert (cfg.num_train_timesteps, cfg.num_inference_steps, cfg.beta_schedule) == (
        100,
        10,
        "squaredcos_cap_v2",
    )
    assert cfg.noise_samples == 8 and cfg.clip_sample and cfg.prediction_type == "epsilon"
    assert (cfg.obs_horizon, cfg.pred_horizon, cfg.action_horizon) == (2, 16, 8)
    assert cfg.num_obs_tokens == 7
    pe = cfg.point_encoder
    assert (pe.num_group, pe.group_size, pe.patch_dropout, pe.drop_path_rate) == (512, 32, 0.5, 0.2)
    assert cfg.augment_at_inference is False  # our departure: augmentation only in training mode


def test_info_command_prints_counts(capsys):
    from fp3.commands.info import Config, main

    assert main(Config(model="large")) == 0
    out = capsys.readouterr().out
    assert "1,302,338,186" in out and "point_encoder[wrist]" in out


@pytest.mark.parametrize("listing", ["fp3-release-state-dict.tsv", "fp3-release-lora-keys.tsv"])
def test_a_released_layout_state_dict_loads_with_every_key_mapped(large_meta, listing):
    from fp3.model.release_layout import from_release

    keys = _tsv(listing)
    sd = {
        k: torch.empty(s, device="meta", dtype=torch.int64 if "num_batches" in k else torch.float32)
        for k, s in keys.items()
    }
    ours = from_release(large_meta, sd)
    want = large_meta.state_dict()
    assert set(ours) == set(want)
    assert all(tuple(ours[k].shape) == tuple(v.shape) for k, v in want.items())


def test_uni3d_l_names_map_onto_the_large_encoder(large_meta):
    """Uni3D-L's names (FP3's recipe in reverse) built from the released keys map strictly onto our encoder."""
    from fp3.model.checkpoint import map_uni3d

    prefix = "policy.obs_encoder.nets.obs.obs_nets.camera/pointcloud/hand_camera_left_pcd_4000."
    sd = {}
    for k, s in _tsv("fp3-release-state-dict.tsv").items():
        if k.startswith(prefix):
            rest = k[len(prefix) :]
            rest = "visual." + rest[len("visual_") :] if rest.startswith("visual_") else rest
            sd["point_encoder." + rest] = torch.empty(s, device="meta", dtype=torch.float16)
    sd["point_encoder.visual.head.weight"] = torch.empty(1000, 1024, device="meta", dtype=torch.float16)
    sd["logit_scale"] = torch.empty((), device="meta")
    mapped, ignored = map_uni3d(sd, large_meta.point_encoders["wrist"])
    assert ignored == ["logit_scale", "point_encoder.visual.head.weight"]
    assert set(mapped) == set(large_meta.point_encoders["wrist"].state_dict())
    assert "visual_blocks.23.mlp.fc1_g.weight" in mapped and mapped["cls_pos"].dtype == torch.float32


def test_meta_build_gives_timm_eva_its_drop_path_floats_and_keeps_weights_on_meta():
    """timm's EVA up to at least 1.0.19 calls ``Tensor.item()`` on ``torch.linspace`` while building: the meta build
    gives that linspace a CPU tensor and nothing else (what timm 1.0.8 needs; checked by hand against it)."""
    from fp3.model.uni3d import _linspace_on_cpu

    with torch.device("meta"):
        with pytest.raises(RuntimeError, match="meta"):
            [x.item() for x in torch.linspace(0, 0.1, 4)]
        with _linspace_on_cpu():
            rates = [x.item() for x in torch.linspace(0, 0.1, 4)]
            weight = torch.nn.Linear(3, 3).weight
    assert rates == pytest.approx([0.0, 0.1 / 3, 0.2 / 3, 0.1])
    assert weight.device.type == "meta"
    with torch.device("meta"):
        model = FP3Model(get_config("tiny"))
    assert {p.device.type for p in model.parameters()} == {"meta"}
