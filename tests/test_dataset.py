"""The training dataset: released window alignment by a hand-computed example, 10-D actions and 7-D proprio,
rotation conversions against scipy, min-max normalisation, NaN errors, released files, DataLoader workers."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from fp3.data.dataset import DatasetConfig, FP3Dataset, window_indices
from fp3.data.errors import NonFiniteSampleError
from fp3.data.normalize import NormStats
from fp3.data.processed import (
    ManifestEntry,
    ProcessedEpisode,
    released_rot6d,
    write_manifest,
    write_processed,
)
from robot.geometry import rotation_from_6d, rotation_to_6d

N = 32


def episode(
    T: int, *, offset: float = 0.0, instruction: str = "fold the towel", nan_at: int | None = None
) -> ProcessedEpisode:
    """Step t: flange x = offset + t/100 (so actions name their step), yaw 0.1 t, gripper t/T; clouds hold t."""
    t = np.arange(T, dtype=np.float64)
    cart = np.c_[offset + t / 100, np.full(T, 0.1), np.full(T, 0.3), np.full(T, np.pi), np.zeros(T), 0.1 * t]
    act = cart.copy()
    act[:, 0] += 0.001  # the target leads the state
    clouds = {
        r: np.broadcast_to(t[:, None, None], (T, N, 6)).astype(np.float32).copy()
        for r in ("wrist", "third_person")
    }
    for c in clouds.values():
        c[..., 1] = np.arange(N)  # distinct points within a cloud
    clouds["wrist"][..., 3:] = 0.5
    if nan_at is not None:
        clouds["third_person"][nan_at, 3, 0] = np.nan
    return ProcessedEpisode(
        clouds=clouds,
        cartesian_position=cart,
        gripper_position=t / T,
        action_cartesian_position=act,
        action_gripper_position=t / T,
        instruction=instruction,
        attrs={"fp3_convert_settings": "{}"},
    )


def make_files(tmp_path, specs):
    entries = []
    for i, (T, kw) in enumerate(specs):
        p = tmp_path / f"ep{i}" / "trajectory_pcd.h5"
        write_processed(p, episode(T, **kw))
        entries.append(ManifestEntry(path=f"ep{i}/trajectory_pcd.h5", lang=""))
    write_manifest(tmp_path / "manifest.json", entries)
    return tmp_path / "manifest.json"


def test_window_indices_match_the_released_alignment_by_hand():
    # robomimic get_sequence_from_demo, frame_stack 2, seq_length 15, pad both ends with the edge value
    obs, act = window_indices(0, 5)
    assert obs.tolist() == [0, 0]
    assert act.tolist() == [0, 0, 1, 2, 3, 4] + [4] * 10
    obs, act = window_indices(3, 5)
    assert obs.tolist() == [2, 3]
    assert act.tolist() == [2, 3, 4] + [4] * 13
    obs, act = window_indices(20, 40)
    assert obs.tolist() == [19, 20] and act.tolist() == list(range(19, 35))


def test_samples_are_released_windows_with_10d_actions_and_7d_proprio(tmp_path):
    manifest = make_files(tmp_path, [(5, {}), (3, {"offset": 1.0})])
    ds = FP3Dataset(manifest)
    assert len(ds) == 8  # one sample per step, as with pad_frame_stack and pad_seq_length
    item = ds.raw_item(1)  # episode 0, t = 1
    assert item["episode"] == 0 and item["step"] == 1
    np.testing.assert_array_equal(item["pointcloud/third_person"][:, 0, 0], [0, 1])  # frames t-1, t
    assert item["pointcloud/wrist"].shape == (2, N, 6)
    steps = np.round((item["actions_raw"][:, 0] - 0.001) * 100).astype(int)
    assert steps.tolist() == [0, 1, 2, 3, 4] + [4] * 11  # actions t-1 .. t+14, edge padded
    assert item["actions_raw"].shape == (16, 10)
    R = Rotation.from_euler("xyz", [np.pi, 0, 0.1 * 3]).as_matrix()
    np.testing.assert_allclose(
        item["actions_raw"][3, 3:9], R[:2].reshape(6), atol=1e-12
    )  # rows of R at step t-1+3 = 3
    np.testing.assert_allclose(item["actions_raw"][:, 9], np.r_[[0, 1, 2, 3, 4], [4] * 11] / 5)
    assert item["proprio"].shape == (2, 7)
    np.testing.assert_allclose(item["proprio"][1], [0.01, 0.1, 0.3, np.pi, 0, 0.1, 0.2], rtol=1e-6)
    last = ds.raw_item(7)  # episode 1, t = 2 (its last step)
    assert last["episode"] == 1 and last["step"] == 2
    np.testing.assert_array_equal(last["pointcloud/wrist"][:, 0, 0], [1, 2])
    t = ds[1]
    assert t["actions"].dtype == torch.float32 and t["actions"].abs().max() <= 1.0
    assert t["instruction"] == "fold the towel" and "lang_emb" not in t


def test_rotation_6d_round_trips_against_scipy():
    Rs = Rotation.random(200, random_state=0)
    M = Rs.as_matrix()
    r6 = rotation_to_6d(M)
    np.testing.assert_allclose(r6, M[:, :2, :].reshape(200, 6))  # first two rows, as released
    np.testing.assert_allclose(rotation_from_6d(r6), M, atol=1e-12)
    noisy = r6 + np.random.default_rng(0).normal(0, 1e-3, r6.shape)
    back = Rotation.from_matrix(rotation_from_6d(noisy))
    assert np.all((back.inv() * Rs).magnitude() < 5e-3)
    # the released converter: PyTorch3D euler_angles_to_matrix(e, "XYZ") = R_X(a) R_Y(b) R_Z(c), by hand
    e = np.array([0.3, -0.5, 1.1])
    Rx = np.array([[1, 0, 0], [0, np.cos(e[0]), -np.sin(e[0])], [0, np.sin(e[0]), np.cos(e[0])]])
    Ry = np.array([[np.cos(e[1]), 0, np.sin(e[1])], [0, 1, 0], [-np.sin(e[1]), 0, np.cos(e[1])]])
    Rz = np.array([[np.cos(e[2]), -np.sin(e[2]), 0], [np.sin(e[2]), np.cos(e[2]), 0], [0, 0, 1]])
    np.testing.assert_allclose(released_rot6d(e)[0], (Rx @ Ry @ Rz)[:2].reshape(6), atol=1e-12)
    assert not np.allclose(released_rot6d(e)[0], rotation_to_6d(Rotation.from_euler("xyz", e).as_matrix()))


def test_min_max_normalisation_round_trip_and_released_formula(tmp_path):
    rng = np.random.default_rng(0)
    a = rng.normal(size=(100, 10))
    a[:, 4] = 0.25  # constant: left unscaled
    a[:, 5] = 0.25 + np.linspace(0, 5e-5, 100)  # range under 1e-4: left unscaled
    s = NormStats.from_data([a[:60], a[60:]])
    y = s.normalize_action(a)
    np.testing.assert_allclose(s.unnormalize_action(y), a, atol=1e-12)
    k = [0, 1, 2, 3, 6, 7, 8, 9]
    np.testing.assert_allclose(y[:, k].min(axis=0), -0.999999)
    np.testing.assert_allclose(y[:, k].max(axis=0), 0.999999)
    np.testing.assert_allclose(y[:, 4], 0.0, atol=1e-12)
    np.testing.assert_allclose(s.scale[[4, 5]], 1.0)
    np.testing.assert_allclose(y[:, 5], a[:, 5] - a[:, 5].min(), atol=1e-12)
    # released: scale = (max - min) / (2 * 0.999999), offset = min + scale * 0.999999
    lo, hi = a[:, 0].min(), a[:, 0].max()
    sc = (hi - lo) / 1.999998
    assert s.scale[0] == pytest.approx(sc) and s.offset[0] == pytest.approx(lo + sc * 0.999999)
    s.save(tmp_path / "stats.json")
    s2 = NormStats.load(tmp_path / "stats.json")
    np.testing.assert_allclose(s2.normalize_action(a), y)
    rel = s.to_release()
    assert list(rel) == ["action/abs_pos", "action/abs_rot_6d", "action/gripper_position"]
    assert rel["action/abs_rot_6d"]["scale"].shape == (1, 6)


def test_nan_in_a_sample_names_episode_and_step(tmp_path):
    manifest = make_files(tmp_path, [(6, {"nan_at": 4})])
    ds = FP3Dataset(manifest)
    ds.raw_item(2)  # steps 1, 2: fine
    with pytest.raises(NonFiniteSampleError, match=r"ep0/trajectory_pcd.h5.*pointcloud/third_person.*step 4"):
        ds.raw_item(4)


def test_validation_split_uses_training_stats(tmp_path):
    p = tmp_path / "m.json"
    for i, T in enumerate((4, 6)):
        write_processed(tmp_path / f"e{i}.h5", episode(T, offset=float(i)))
    p.write_text(json.dumps([{"path": "e0.h5", "lang": ""}, {"path": "e1.h5", "lang": "", "train": False}]))
    train = FP3Dataset(p)
    val = FP3Dataset(p, split="val", stats=train.stats)
    assert len(train) == 4 and len(val) == 6 and val.stats is train.stats


def test_a_file_the_released_converter_wrote_loads(tmp_path):
    T, n = 4, 8000
    e = np.c_[np.zeros(T), np.linspace(0, 0.4, T), np.full(T, 1.2)]
    cart = np.c_[np.full((T, 3), 0.4), e]
    p = tmp_path / "trajectory_pcd.h5"
    with h5py.File(
        p, "w"
    ) as f:  # keys and dtypes as convert_droid.py + add_lang_to_converted_data.py leave them
        for name in ("hand_camera_left_pcd_4000", "varied_camera_2_left_pcd_4000"):
            f.create_dataset(
                f"observation/camera/pointcloud/{name}",
                data=np.zeros((T, n, 6), np.float16),
                compression="gzip",
            )
        f.create_dataset("observation/robot_state/cartesian_position", data=cart)
        f.create_dataset("observation/robot_state/gripper_position", data=np.zeros(T))
        f.create_dataset("action/cartesian_position", data=cart)
        f.create_dataset("action/abs_pos", data=cart[:, :3])
        f.create_dataset("action/abs_rot_6d", data=released_rot6d(e))
        f.create_dataset("action/gripper_position", data=np.zeros((T, 1)))
        f.create_dataset("observation/lang_fixed/language_raw", data=[b"stand up the cup."] * T)
        f.create_dataset("observation/lang_fixed/language_distilbert", data=np.ones((T, 1024), np.float32))
    ds = FP3Dataset([str(p)], split="all")
    item = ds.raw_item(2)
    assert item["pointcloud/wrist"].shape == (2, n, 6) and item["lang_emb"].shape == (1024,)
    assert item["instruction"] == "stand up the cup."
    # the rotation is recomputed from cartesian_position with DROID's scipy "xyz" (the released 6D was of another matrix)
    np.testing.assert_allclose(
        item["actions_raw"][0, 3:9], rotation_to_6d(Rotation.from_euler("xyz", e[1]).as_matrix()), atol=1e-12
    )


def test_dataloader_with_two_workers_matches_serial(tmp_path):
    manifest = make_files(tmp_path, [(7, {}), (5, {"offset": 0.5})])
    ds = FP3Dataset(manifest)
    serial = [ds[i] for i in range(len(ds))]
    loader = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=2, shuffle=False)
    got = list(loader)
    assert len(got) == len(serial)
    for a, b in zip(got, serial):
        torch.testing.assert_close(a["actions"], b["actions"])
        torch.testing.assert_close(a["pointcloud/third_person"], b["pointcloud/third_person"])
        assert a["episode"] == b["episode"] and a["step"] == b["step"]


def test_point_dropout_is_a_training_option_only(tmp_path):
    manifest = make_files(tmp_path, [(4, {})])
    plain = FP3Dataset(manifest)
    aug = FP3Dataset(manifest, config=DatasetConfig(point_dropout=True))
    x = plain.raw_item(1)["pointcloud/wrist"]
    np.testing.assert_array_equal(plain.raw_item(1)["pointcloud/wrist"], x)  # no augmentation by default
    changed_any = False
    for _ in range(5):
        y = aug.raw_item(1)["pointcloud/wrist"]
        assert y.shape == x.shape
        for f in range(2):
            changed = np.any(y[f] != x[f], axis=1)
            np.testing.assert_array_equal(y[f][changed], np.broadcast_to(x[f][0], (changed.sum(), 6)))
            changed_any |= bool(changed.any())
    assert changed_any


def test_files_with_different_point_counts_are_refused(tmp_path):
    from fp3.data.errors import EpisodeFormatError

    a, b = episode(3), episode(3)
    b.clouds = {r: c[:, :16] for r, c in b.clouds.items()}
    write_processed(tmp_path / "a.h5", a)
    write_processed(tmp_path / "b.h5", b)
    with pytest.raises(EpisodeFormatError, match=r"b.h5: 16 points per view, but .*a.h5 has 32"):
        FP3Dataset([str(tmp_path / "a.h5"), str(tmp_path / "b.h5")], split="all")


def test_the_perception_settings_of_the_files_are_exposed_and_must_agree(tmp_path):
    from fp3.data.errors import EpisodeFormatError

    box = {"n_points": N, "crop_min": [-1.0, -1.0, 0.01], "crop_max": [1.0, 1.0, 1.0]}
    for name, perception in (("a", box), ("b", box), ("c", dict(box, crop_min=[-1.0, -1.0, -1.0]))):
        ep = episode(3)
        ep.attrs = {"fp3_convert_settings": json.dumps({"perception": perception})}
        write_processed(tmp_path / f"{name}.h5", ep)
    same = FP3Dataset([str(tmp_path / "a.h5"), str(tmp_path / "b.h5")], split="all")
    assert same.perception == box
    with pytest.raises(EpisodeFormatError, match=r"c.h5 was converted with other perception settings"):
        FP3Dataset([str(tmp_path / "a.h5"), str(tmp_path / "c.h5")], split="all")
    assert FP3Dataset(make_files(tmp_path / "old", [(3, {})]), split="all").perception is None


def test_manifest_errors_name_the_manifest_split_and_missing_paths(tmp_path):
    from fp3.data.dataset import select_entries
    from fp3.data.errors import EmptySplitError, ManifestError, MissingEpisodeError

    m = tmp_path / "manifest.json"
    m.write_text("[]")
    with pytest.raises(EmptySplitError, match=r"manifest .*manifest.json lists no episodes"):
        FP3Dataset(m)
    write_processed(tmp_path / "a.h5", episode(4))
    m.write_text(json.dumps([{"path": "a.h5", "lang": "x", "train": True}]))
    with pytest.raises(EmptySplitError, match=r"manifest.json: no episodes for split 'val': all 1 are train"):
        FP3Dataset(m, split="val")
    m.write_text(json.dumps([{"path": "a.h5", "lang": "x", "train": False}]))
    with pytest.raises(EmptySplitError, match=r"no entry has train true \(all 1 are held out\)"):
        FP3Dataset(m, split="train")
    entries = [{"path": "a.h5", "lang": "x"}] + [
        {"path": f"gone/{i}/trajectory_pcd.h5", "lang": "x"} for i in range(5)
    ]
    m.write_text(json.dumps(entries))
    with pytest.raises(
        MissingEpisodeError,
        match=r"manifest.json: 5 episode file\(s\) of split 'train' missing: "
        r".*gone/0/trajectory_pcd.h5.*\(and 2 more\)",
    ) as e:
        FP3Dataset(m)
    assert str(tmp_path / "a.h5") not in str(e.value)  # only the missing ones are named
    with pytest.raises(ManifestError, match="no such file"):
        FP3Dataset(tmp_path / "nope.json")
    with pytest.raises(ManifestError, match="no manifest given"):
        select_entries("")
    assert [x.path for x in select_entries([tmp_path / "a.h5"])] == [str(tmp_path / "a.h5")]


def test_stats_files_of_the_earlier_data_format_still_load(tmp_path):
    """norm_stats.json written before the two NormStats classes became one ({format: fp3-minmax-1, min, max})."""
    lo, hi = np.zeros(10), np.r_[np.ones(9), 0.0]
    (tmp_path / "old.json").write_text(
        json.dumps({"format": "fp3-minmax-1", "min": lo.tolist(), "max": hi.tolist()})
    )
    s = NormStats.load(tmp_path / "old.json")
    assert s == NormStats(action_min=lo, action_max=hi)
    np.testing.assert_allclose(
        s.normalize_action(hi), np.r_[np.full(9, 0.999999), 0.0]
    )  # gripper: range 0, unscaled
