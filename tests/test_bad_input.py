"""Bad input never costs a run: the CLI, driven as a user would in a temporary folder, answers each mistake with
one line naming the file or option (exit status 2, or 1 where a command reports a refusal), no traceback, and
no change to what was already there (checked by md5)."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import h5py
import numpy as np
import pytest

from fp3.cli import main

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def md5s(root: Path) -> dict[str, str]:
    """md5 of every file under ``root`` (the proof that nothing was touched)."""
    return {
        str(p.relative_to(root)): hashlib.md5(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def run_cli(capsys, *argv: str) -> tuple[int, str, str]:
    try:
        rc = main(list(argv))
    except SystemExit as e:  # tyro reports a config's own check (__post_init__) in its box, exit status 2
        rc = e.code
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err
    return rc, out, err


def one_error_line(err: str, command: str) -> str:
    """The single ``fp3 <command>: ...`` line of ``err`` (warnings and log lines aside)."""
    notice = "no --text-encoder given"  # fp3 convert's standing notice, in the same form
    lines = [x for x in err.splitlines() if x.startswith(f"fp3 {command}: ") and notice not in x]
    assert len(lines) == 1, err
    return lines[0]


@pytest.fixture(autouse=True)
def in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # default outputs (eval, calibration fallback) land here, not in the repo
    return tmp_path


@pytest.fixture(scope="module")
def manifest(tmp_path_factory):
    from fp3.training.synthetic import write_synthetic_dataset

    return write_synthetic_dataset(
        tmp_path_factory.mktemp("data"), n_train=2, n_val=0, length=12, n_points=64
    )


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    import torch

    from fp3.model.checkpoint import save_checkpoint
    from fp3.model.config import get_config
    from fp3.model.model import FP3Model

    torch.manual_seed(0)
    return save_checkpoint(tmp_path_factory.mktemp("ck") / "tiny", FP3Model(get_config("tiny")))


def fake_run(out: Path, steps: tuple[int, ...] = (2,)) -> None:
    """The folder of an earlier run: checkpoints (with their state file), LATEST and metrics."""
    from fp3.training import state as tstate

    for s in steps:
        d = out / "checkpoints" / tstate.step_dir_name(s)
        d.mkdir(parents=True)
        (d / tstate.STATE_FILE).write_bytes(os.urandom(64))
        (d / "model.safetensors").write_bytes(os.urandom(64))
    (out / "checkpoints" / "LATEST").write_text(tstate.step_dir_name(steps[-1]) + "\n")
    (out / "metrics.jsonl").write_text('{"step": 1, "loss": 1.0}\n')


TRAIN = (
    "--model",
    "tiny",
    "--global-batch",
    "2",
    "--micro-batch",
    "1",
    "--noise-samples",
    "2",
    "--num-workers",
    "0",
    "--no-progress",
    "--no-tensorboard",
    "--val-every",
    "0",
    "--action-eval-every",
    "0",
)


# ---------------------------------------------------------------------------------- 1: nothing overwritten
def test_train_refuses_an_out_holding_a_run(manifest, tmp_path, capsys):
    out = tmp_path / "run"
    fake_run(out)
    before = md5s(out)
    rc, _, err = run_cli(
        capsys, "train", "--manifest", str(manifest), "--out", str(out), "--steps", "1", *TRAIN
    )
    line = one_error_line(err, "train")
    assert rc != 0 and f"--out {out}" in line and "--resume" in line and "--overwrite" in line
    assert md5s(out) == before


def test_train_refuses_an_out_that_is_a_file_or_under_one(manifest, tmp_path, capsys):
    f = tmp_path / "afile"
    f.write_text("keep")
    for out in (f, f / "run"):
        rc, _, err = run_cli(capsys, "train", "--manifest", str(manifest), "--out", str(out), *TRAIN)
        assert rc != 0 and "is a file" in one_error_line(err, "train")
    assert f.read_text() == "keep"


def test_resume_and_overwrite_together_are_refused(capsys):
    rc, _, err = run_cli(capsys, "train", "--resume", "--overwrite", "--manifest", "m.json")
    assert rc == 2 and "not both" in err


def test_pruning_keeps_the_newest_checkpoint_and_latest_names_it(tmp_path):
    from fp3.training import state as tstate

    out = tmp_path / "run"
    fake_run(out, steps=(2,))  # a stale checkpoint of a higher step, from another run
    root = tstate.checkpoint_root(out)
    tmp = tstate.tmp_dir(root, 1)
    (tmp / tstate.STATE_FILE).write_bytes(b"new")
    final = root / tstate.step_dir_name(1)
    tstate.commit(tmp, final)
    tstate.prune(out, keep_last=1, newest=final)
    assert [d.name for _, d in tstate.list_checkpoints(out)] == ["step_00000001"]
    assert (root / "LATEST").read_text().strip() == "step_00000001"
    assert (root / (root / "LATEST").read_text().strip() / tstate.STATE_FILE).read_bytes() == b"new"
    # keep_last larger than what there is: nothing of this run goes
    tmp = tstate.tmp_dir(root, 3)
    (tmp / tstate.STATE_FILE).write_bytes(b"newer")
    tstate.commit(tmp, root / "step_00000003")
    tstate.prune(out, keep_last=1, newest=root / "step_00000003")
    assert [d.name for _, d in tstate.list_checkpoints(out)] == ["step_00000003"]
    assert (root / "LATEST").read_text().strip() == "step_00000003"


@pytest.mark.slow
def test_overwrite_replaces_the_old_run_and_export_names_the_step(manifest, tmp_path, capsys):
    """The issue's case: --steps 1 --keep-last 1 into a folder with step 2 of an older run."""
    out = tmp_path / "run"
    fake_run(out, steps=(2,))
    rc, _, err = run_cli(
        capsys,
        "train",
        "--manifest",
        str(manifest),
        "--out",
        str(out),
        "--steps",
        "1",
        "--keep-last",
        "1",
        "--overwrite",
        *TRAIN,
    )
    assert rc == 0, err
    root = out / "checkpoints"
    assert sorted(p.name for p in root.iterdir()) == ["LATEST", "step_00000001"]
    assert (root / "LATEST").read_text().strip() == "step_00000001"
    assert [json.loads(x)["step"] for x in (out / "metrics.jsonl").read_text().splitlines()] == [1]
    rc, out_text, err = run_cli(capsys, "export", "--checkpoint", str(out), "--out", str(tmp_path / "plain"))
    assert rc == 0, err
    assert "(step 1)" in out_text and "step_00000001" in out_text
    # a second export into the same folder is refused, the first one untouched
    before = md5s(tmp_path / "plain")
    rc, _, err = run_cli(capsys, "export", "--checkpoint", str(out), "--out", str(tmp_path / "plain"))
    assert rc != 0 and "--overwrite" in one_error_line(err, "export")
    assert md5s(tmp_path / "plain") == before


def test_eval_refuses_an_out_holding_an_earlier_eval(tmp_path, capsys):
    out = tmp_path / "ev"
    out.mkdir()
    (out / "trials.jsonl").write_text('{"trial": 0}\n')
    (out / "results.md").write_text("| table |\n")
    before = md5s(out)
    rc, _, err = run_cli(capsys, "eval", "--policy", "hold", "--trials", "1", "--out", str(out))
    line = one_error_line(err, "eval")
    assert rc == 2 and str(out) in line and "--overwrite" in line
    assert md5s(out) == before


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (("--trials", "3", "--trials-per-scene", "5"), "--trials-per-scene (5) exceeds --trials (3)"),
        (("--max-seconds", "-1"), "--max-seconds must be > 0"),
        (("--max-seconds", "0"), "--max-seconds must be > 0"),
    ],
)
def test_eval_refuses_options_that_cannot_score(args, words, tmp_path, capsys):
    rc, _, err = run_cli(capsys, "eval", "--policy", "hold", "--out", str(tmp_path / "ev"), *args)
    line = one_error_line(err, "eval")
    assert rc == 2 and words in line
    assert "eval: eval:" not in line  # the command is named once
    assert not (tmp_path / "ev").exists()


# ---------------------------------------------------------------------------------- 4: one line for a bad file
def _broken_checkpoints(root: Path, good: Path) -> dict[str, tuple[Path, str]]:
    """name -> (checkpoint folder, what the message must name)."""
    import shutil

    cases = {}
    for name in ("truncated", "random", "wide", "extra", "binary_config"):
        d = root / name
        shutil.copytree(good, d)
        cases[name] = d
    w = cases["truncated"] / "model.safetensors"
    w.write_bytes(w.read_bytes()[: w.stat().st_size // 2])
    (cases["random"] / "model.safetensors").write_bytes(os.urandom(4096))
    cfg = json.loads((good / "config.json").read_text())
    (cases["wide"] / "config.json").write_text(json.dumps({**cfg, "width": "wide"}))
    (cases["extra"] / "extra.json").write_text("{not json")
    (cases["binary_config"] / "config.json").write_bytes(b"\xff\xfe\x00" + os.urandom(64))
    (root / "empty").mkdir()
    return {
        "truncated": (cases["truncated"], "model.safetensors"),
        "random": (cases["random"], "model.safetensors"),
        "wide": (cases["wide"], "'width'"),
        "extra": (cases["extra"], "extra.json"),
        "binary_config": (cases["binary_config"], "config.json"),
        "empty": (root / "empty", "missing"),
    }


def test_broken_checkpoints_are_one_line_each(tiny_checkpoint, tmp_path, capsys):
    for name, (folder, words) in _broken_checkpoints(tmp_path / "bad", tiny_checkpoint).items():
        before = md5s(folder)
        rc, _, err = run_cli(
            capsys,
            "eval",
            "--checkpoint",
            str(folder),
            "--out",
            str(tmp_path / f"ev-{name}"),
            "--zero-language",
        )
        line = one_error_line(err, "eval")
        assert rc == 2 and str(folder) in line and words in line, (name, line)
        assert md5s(folder) == before


def test_debug_shows_the_traceback_and_bugs_keep_theirs(tmp_path, capsys, monkeypatch):
    from robot.errors import ConfigError

    with pytest.raises(ConfigError):
        main(["--debug", "calibrate", "board", "--out", str(tmp_path / "b.png")])
    from fp3.commands import info

    def buggy(config):
        return {}["not a user error"]

    monkeypatch.setattr(info, "main", buggy)
    with pytest.raises(KeyError):
        main(["info"])


@pytest.mark.parametrize(
    ("overrides", "words"),
    [
        ('{"width": "wide"}', "'width'"),
        ('{"bogus": 1}', "bogus"),
        ('{"noise_samples": "x"}', "noise_samples"),
        ("[1]", "JSON object"),
    ],
)
def test_bad_model_overrides_name_the_field(overrides, words, manifest, tmp_path, capsys):
    rc, _, err = run_cli(
        capsys,
        "train",
        "--manifest",
        str(manifest),
        "--out",
        str(tmp_path / "r"),
        "--model-overrides",
        overrides,
        *TRAIN,
    )
    line = one_error_line(err, "train")
    assert rc != 0 and "--model-overrides" in line and words in line
    assert not (tmp_path / "r" / "checkpoints").exists()


@pytest.mark.parametrize("device", ["bogus", "cuda:7"])
def test_bad_device_is_one_line_before_loading(device, tiny_checkpoint, tmp_path, capsys):
    import torch

    if device.startswith("cuda") and torch.cuda.device_count() > 7:
        pytest.skip("this machine has a cuda:7")
    rc, _, err = run_cli(
        capsys, "eval", "--checkpoint", str(tiny_checkpoint), "--device", device, "--out", str(tmp_path / "e")
    )
    line = one_error_line(err, "eval")
    assert rc == 2 and f"--device {device}" in line
    rc, _, err = run_cli(
        capsys, "train", "--manifest", "m.json", "--device", device, "--out", str(tmp_path / "r")
    )
    assert rc != 0 and f"--device {device}" in one_error_line(err, "train")


@pytest.mark.parametrize("where", [0.0, 1 / 3])  # the header; the index of the datasets (bytes in the
def test_damaged_processed_file_is_named(where, tmp_path):  # data themselves are values, checked as such)
    from fp3.data.dataset import FP3Dataset
    from fp3.data.errors import EpisodeFormatError
    from fp3.data.processed import read_manifest
    from fp3.training.synthetic import write_synthetic_dataset

    m = write_synthetic_dataset(tmp_path / "d", n_train=1, n_val=0, length=8, n_points=32)
    path = Path(read_manifest(m)[0].path)
    data = bytearray(path.read_bytes())
    at = int(len(data) * where)
    data[at : at + 2000] = np.random.default_rng(0).bytes(2000)  # random bytes inside the file
    path.write_bytes(bytes(data))
    with pytest.raises(EpisodeFormatError, match=str(path)):
        ds = FP3Dataset(m, split="train")
        for i in range(len(ds)):
            ds[i]


def test_folders_and_binary_files_are_named_as_such(tmp_path, capsys):
    folder = tmp_path / "adir"
    folder.mkdir()
    binary = tmp_path / "blob.toml"
    binary.write_bytes(b"\xff\xfe\x00\x01" + os.urandom(200))
    for plan in (folder, binary):
        rc, _, err = run_cli(capsys, "collect", "--plan", str(plan), "--teleop", "scripted", "--root", "r")
        assert rc == 2 and str(plan) in one_error_line(err, "collect")
    rc, _, err = run_cli(capsys, "train", "--manifest", str(folder), "--out", str(tmp_path / "r"), *TRAIN)
    line = one_error_line(err, "train")
    assert "is a folder" in line and str(folder) in line
    rc, _, err = run_cli(capsys, "check-hardware", "--config", str(folder))
    assert rc != 0 and "is a folder" in err and "Traceback" not in err
    assert not (tmp_path / "r").exists()


# ---------------------------------------------------------------------------------- 2: validate before work
def test_calibrate_run_checks_its_file_before_moving(tmp_path, capsys):
    f = tmp_path / "afile"
    f.write_text("keep")
    for target in (f / "calibration.json", tmp_path):
        rc, out, err = run_cli(capsys, "calibrate", "run", "--robot", "sim", "--file", str(target))
        assert rc == 2 and str(target) in err and "nothing was moved" in err
        assert "ACCEPTED" not in out and "views" not in out  # nothing was rendered or solved
    corrupt = tmp_path / "calib.json"
    corrupt.write_text("{broken")
    rc, _, err = run_cli(capsys, "calibrate", "run", "--robot", "sim", "--file", str(corrupt))
    assert rc == 2 and str(corrupt) in err and corrupt.read_text() == "{broken"


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (("--method", "bogus"), "--method"),
        (("--views", "0"), "--views"),
        (("--settle-s", "-1"), "--settle-s"),
        # issue 26: these named the field (print_scale), ran on (--start-distance -1, a NaN prior), or
        # refused every result with "limit 0%" (--max-scale-error 0)
        (("--twin-print-scale", "3"), "--twin-print-scale must be within 0.5..2"),
        (("--max-scale-error", "0"), "--max-scale-error must be a fraction"),
        (("--start-distance", "-1"), "--start-distance must be"),
        (("--prior-pose", "0", "0", "0", "0", "0", "nan"), "--prior-pose must be finite"),
        (("--width", "8"), "--width and --height must be within 16..4096"),
    ],
)
def test_calibrate_run_refuses_bad_options_when_read(args, words, capsys):
    rc, out, err = run_cli(capsys, "calibrate", "run", "--robot", "sim", *args)
    assert rc == 2 and words in one_error_line(err, "calibrate") and "views" not in out


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (("--max-translation-mm", "-1"), "--max-translation-mm and --max-rotation-deg must be > 0"),
        (("--width", "0"), "--width and --height must be within 16..4096"),
        (("--max-age-hours", "-1"), "--max-age-hours must be >= 0"),
    ],
)
def test_calibrate_verify_refuses_bad_options_by_their_names(args, words, tmp_path, capsys):
    rc, out, err = run_cli(
        capsys, "calibrate", "verify", "--robot", "sim", "--file", str(tmp_path / "none.json"), *args
    )
    assert rc == 2 and words in one_error_line(err, "calibrate verify") and "PASS" not in out


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (("--board.squares-x", "1"), "--board.squares-x and --board.squares-y must be >= 3"),
        (("--board.marker-length", "0.03"), "--board.marker-length (0.03) < --board.square-length"),
    ],
)
def test_board_options_are_named_as_typed(args, words, capsys):
    """tyro reports BoardConfig's own check in its box; the text names the options (was: squares_x ...)."""
    rc, _, err = run_cli(capsys, "calibrate", "run", "--robot", "sim", *args)
    assert rc == 2 and words in " ".join(line.strip("│ ") for line in err.splitlines())


def test_calibrate_verify_refuses_a_file_with_no_camera(tmp_path, capsys):
    """A calibration file whose 'cameras' is empty has nothing to verify: one line naming it (was: a KeyError
    traceback from `_verify_sim`, issue 26)."""
    empty = tmp_path / "calibration.json"
    empty.write_text(json.dumps({"format": "fp3-calibration/1", "cameras": {}}))
    before = md5s(tmp_path)
    rc, out, err = run_cli(capsys, "calibrate", "verify", "--robot", "sim", "--file", str(empty))
    line = one_error_line(err, "calibrate verify")
    assert rc == 1 and str(empty) in line and "no camera calibration" in line and "fp3 calibrate run" in line
    assert "PASS" not in out and md5s(tmp_path) == before


def test_calibration_is_kept_in_a_fallback_file_when_saving_fails(tmp_path, capsys, monkeypatch):
    import time

    import fp3.commands.calibrate as cal
    from calibration.store import CalibrationEntry, CalibrationStore
    from robot.types import CameraRole

    entry = CalibrationEntry(
        serial="123",
        role=CameraRole.THIRD_PERSON,
        T_parent_cam=np.eye(4),
        method="tsai",
        n_views=12,
        n_inliers=12,
        residuals={},
        K=np.eye(3),
        image_size=(640, 360),
        timestamp=time.time(),
        duration_s=1.0,
    )
    monkeypatch.setattr("calibration.store.entry_from_result", lambda *a, **k: entry)

    class Collected:
        serial, K, image_size, seconds = "123", np.eye(3), (640, 360), 1.0

    parent = tmp_path / "site"
    target = parent / "calibration.json"
    parent.write_text("a file appeared where the folder was")  # after the check at the start
    rc = cal._save(cal.Run(), Collected(), object(), str(target))
    err = capsys.readouterr().err
    assert rc == cal.REFUSED and str(target) in err
    (fallback,) = tmp_path.glob("calibration-123-*.json")
    assert str(fallback) in err
    saved = CalibrationStore.load(fallback).entry(CameraRole.THIRD_PERSON)
    np.testing.assert_array_equal(saved.T_parent_cam, np.eye(4))


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (("--out", "board.png"), ".pdf"),
        (("--out", "afile/board.pdf"), "is a file"),
        (("--out", "adir"), ".pdf"),
        (("--out", "adir.pdf"), "is a folder"),
        (("--out", "old.pdf"), "exists already"),
        (("--dpi", "0"), "--dpi"),
        (("--margin-mm", "-5"), "--margin-mm"),
    ],
)
def test_calibrate_board_refuses_bad_outputs_and_options(args, words, tmp_path, capsys):
    (tmp_path / "afile").write_text("keep")
    (tmp_path / "adir").mkdir()
    (tmp_path / "adir.pdf").mkdir()
    (tmp_path / "old.pdf").write_bytes(b"%PDF old")
    before = md5s(tmp_path)
    rc, _, err = run_cli(capsys, "calibrate", "board", *args)
    assert rc == 2 and words in one_error_line(err, "calibrate")
    assert md5s(tmp_path) == before and not (tmp_path / "board.png").exists()


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_calibrate_board_refuses_a_read_only_folder(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        rc, _, err = run_cli(capsys, "calibrate", "board", "--out", str(ro / "b.pdf"))
        assert rc == 2 and "not writable" in one_error_line(err, "calibrate")
    finally:
        ro.chmod(0o700)


@pytest.mark.parametrize("speed", ["0", "-1", "nan"])
def test_collect_refuses_a_speed_that_cannot_move(speed, tmp_path, capsys):
    plan = Path(__file__).parents[1] / "examples" / "plan.example.toml"
    if not plan.is_file():
        plan = next((Path(__file__).parents[1] / "examples").glob("*plan*.toml"))
    rc, _, err = run_cli(
        capsys,
        "collect",
        "--plan",
        str(plan),
        "--teleop",
        "scripted",
        "--root",
        str(tmp_path / "r"),
        "--scripted-speed",
        speed,
    )
    assert rc == 2 and "--scripted-speed" in one_error_line(err, "collect")
    assert not (tmp_path / "r").exists()  # no partial episode, no failures filed


def test_collect_refuses_a_root_that_is_a_file(tmp_path, capsys):
    plan = next((Path(__file__).parents[1] / "examples").glob("*plan*.toml"))
    (tmp_path / "root").write_text("keep")
    rc, _, err = run_cli(
        capsys, "collect", "--plan", str(plan), "--teleop", "scripted", "--root", str(tmp_path / "root")
    )
    assert rc == 2 and "--root" in one_error_line(err, "collect")
    assert (tmp_path / "root").read_text() == "keep"


def test_scripted_experts_refuse_a_bad_speed():
    from robot.errors import ConfigError
    from teleop.experts import TaskExpert

    for speed in (0.0, -1.0, float("inf")):
        with pytest.raises(ConfigError, match="--scripted-speed"):
            TaskExpert(None, None, speed=speed)


def test_run_reads_the_site_config_and_calibration_before_the_checkpoint(tmp_path, capsys, monkeypatch):
    from fakes.fixtures import write_fake_site

    import fp3.runner

    def no_load(*a, **k):
        raise AssertionError("the checkpoint was loaded before the site config was read")

    monkeypatch.setattr(fp3.runner.FP3ChunkPolicy, "from_checkpoint", no_load)
    site = write_fake_site(tmp_path)  # names calib.json, which does not exist
    ck = tmp_path / "ck"
    ck.mkdir()
    rc, _, err = run_cli(
        capsys, "run", "--robot", "franka", "--site-config", str(site), "--checkpoint", str(ck)
    )
    line = one_error_line(err, "run")
    assert rc == 2 and "calib.json" in line


# ---------------------------------------------------------------------------------- 3: implausible data
def _set(ep: Path, key: str, fn) -> None:
    with h5py.File(ep / "trajectory.h5", "a") as f:
        a = f[key][()]
        f[key][...] = fn(a)


def _nan(a):
    a = a.copy()
    a[1, 0] = np.nan
    return a


def _far(a):
    a = a.copy()
    a[2, 0] = 1e6
    return a


def _jump(a):
    a = a.copy()
    a[2:, 1] += 0.8
    return a


def _random_bytes(a):
    return np.frombuffer(os.urandom(a.size * 8), dtype=np.float64).reshape(a.shape).copy()


def test_convert_refuses_implausible_episodes_by_name(tmp_path, capsys):
    from test_raw_episode import write_episode

    from fp3.data.normalize import stats_beside
    from fp3.data.processed import read_manifest

    raw = tmp_path / "raw"
    good = [write_episode(raw, 4, now=1_700_000_000 + i) for i in range(2)]
    cases = {
        "nan action": ("action/cartesian_position", _nan, "NaN"),
        "far action": ("action/cartesian_position", _far, "from the robot base"),
        "jump": ("observation/robot_state/cartesian_position", _jump, "jumps"),
        "random": ("action/cartesian_position", _random_bytes, "action/cartesian_position"),
    }
    bad = {}
    for i, (_name, (key, fn, words)) in enumerate(cases.items()):
        ep = write_episode(raw, 4, now=1_700_000_100 + i)
        _set(ep, key, fn)
        bad[str(ep)] = words
    raw_before = md5s(raw)
    out = tmp_path / "out"
    rc, text, err = run_cli(
        capsys,
        "convert",
        "--input",
        str(raw),
        "--output",
        str(out),
        "--n-points",
        "32",
        "--workers",
        "1",
        "--n-val",
        "0",
        "--no-progress",
    )
    assert rc == 1, text + err
    assert "4 of 6 episode(s) failed" in one_error_line(err, "convert")
    for ep, words in bad.items():
        (line,) = [x for x in text.splitlines() if x.startswith(f"FAILED {ep}:")]
        assert words in line, line
    assert sorted(Path(e.path).parent.name for e in read_manifest(out / "manifest.json")) == sorted(
        g.name for g in good
    )
    stats = stats_beside(out / "manifest.json")
    assert max(abs(v) for v in stats.action_max[:3]) < 3.0 and all(np.isfinite(stats.action_max))
    assert md5s(raw) == raw_before
    # a rerun gives the same answer, and leaves the good output alone
    out_before = md5s(out)
    rc2, _, _ = run_cli(
        capsys,
        "convert",
        "--input",
        str(raw),
        "--output",
        str(out),
        "--n-points",
        "32",
        "--workers",
        "1",
        "--n-val",
        "0",
        "--no-progress",
    )
    assert rc2 == 1 and md5s(out) == out_before


def test_convert_leaves_out_an_earlier_output_that_is_not_plausible(tmp_path, capsys):
    from test_raw_episode import write_episode

    from fp3.data.processed import read_manifest

    raw = tmp_path / "raw"
    eps = [write_episode(raw, 4, now=1_700_000_000 + i) for i in range(2)]
    out = tmp_path / "out"
    args = (
        "convert",
        "--input",
        str(raw),
        "--output",
        str(out),
        "--n-points",
        "32",
        "--workers",
        "1",
        "--n-val",
        "0",
        "--no-progress",
    )
    assert run_cli(capsys, *args)[0] == 0
    # an output written by an older version, with a NaN in its actions: skipped as converted, but not listed
    (p0,) = [
        Path(e.path) for e in read_manifest(out / "manifest.json") if Path(e.path).parent.name == eps[0].name
    ]
    with h5py.File(p0, "a") as f:
        a = f["action/abs_pos"][()]
        a[0, 0] = np.nan
        f["action/abs_pos"][...] = a
    rc, text, _ = run_cli(capsys, *args)
    assert rc == 1 and f"FAILED {p0}:" in text and "NaN" in text
    assert [Path(e.path).parent.name for e in read_manifest(out / "manifest.json")] == [eps[1].name]


@pytest.mark.parametrize(
    ("args", "code", "words"),
    [
        (("--workers", "-1"), 2, "--workers"),
        (("--n-val", "-1"), 2, "--n-val"),
        (("--text-encoder", "no.such.module:encode"), 2, "--text-encoder"),
        (("--text-encoder", "json:no_such_function"), 2, "no_such_function"),
        # issue 26: these named PerceptionConfig's fields (perception.n_points, crop_max) or were taken
        (("--n-points", "0"), 2, "--n-points must be >= 1"),
        (("--crop-min", "1", "1", "1"), 2, "--crop-min (1.0, 1.0, 1.0) must be below --crop-max"),
        (("--voxel-size", "-1"), 2, "--voxel-size must be >= 0"),
        (("--svo-width", "0"), 2, "--svo-width and --svo-height must be within"),
        (("--intrinsics-resolution", "0", "720"), 2, "--intrinsics-resolution takes W H"),
    ],
)
def test_convert_refuses_bad_options_before_converting(args, code, words, tmp_path, capsys):
    from test_raw_episode import write_episode

    write_episode(tmp_path / "raw", 3, now=1_700_000_000)
    rc, _, err = run_cli(
        capsys,
        "convert",
        "--input",
        str(tmp_path / "raw"),
        "--output",
        str(tmp_path / "out"),
        "--no-progress",
        *args,
    )
    assert rc == code and words in one_error_line(err, "convert")
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").rglob("*.h5"))


def test_convert_refuses_empty_input_and_bad_paths(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    rc, _, err = run_cli(
        capsys,
        "convert",
        "--input",
        str(tmp_path / "empty"),
        "--output",
        str(tmp_path / "o"),
        "--no-progress",
    )
    assert rc == 2 and "no raw episodes" in one_error_line(err, "convert")
    (tmp_path / "afile").write_text("keep")
    rc, _, err = run_cli(
        capsys,
        "convert",
        "--input",
        str(tmp_path / "empty"),
        "--output",
        str(tmp_path / "afile" / "out"),
        "--no-progress",
    )
    assert rc == 2 and "--output" in one_error_line(err, "convert") and "is a file" in err
    rc, _, err = run_cli(
        capsys,
        "convert",
        "--input",
        str(tmp_path / "afile"),
        "--output",
        str(tmp_path / "o"),
        "--no-progress",
    )
    assert rc == 2 and "is a file" in one_error_line(err, "convert")
    assert (tmp_path / "afile").read_text() == "keep"


def test_sanity_bounds_pass_a_real_twin_motion():
    """The bounds refuse nothing a robot does: a 15 Hz circle at the Panda's top speed passes."""
    from fp3.data.sanity import MAX_STEP_M, check_raw_episode

    t = np.arange(60) / 15.0
    r = 0.3
    w = 1.7 / r  # 1.7 m/s along the circle
    xyz = np.c_[0.5 + r * np.cos(w * t), r * np.sin(w * t), 0.4 + 0 * t]
    cart = np.c_[xyz, np.full((60, 3), [np.pi, 0.0, -np.pi])]
    assert np.linalg.norm(np.diff(xyz, axis=0), axis=1).max() < MAX_STEP_M
    check_raw_episode(
        "ep",
        cartesian_position=cart,
        gripper_position=np.linspace(0, 1, 60),
        action_cartesian_position=cart,
        action_gripper_position=np.ones(60),
    )


# ---------------------------------------------------------------------------------- 5: say so before slow work
def test_convert_checkpoint_checks_paths_first_and_says_what_it_reads(tmp_path, capsys):
    folder = tmp_path / "adir"
    folder.mkdir()
    rc, _, err = run_cli(
        capsys, "convert-checkpoint", "--input", str(folder), "--output", str(tmp_path / "o")
    )
    assert rc == 2 and "is a folder" in one_error_line(err, "convert-checkpoint")
    junk = tmp_path / "fp3.pth"
    junk.write_bytes(os.urandom(2048))
    (tmp_path / "afile").write_text("keep")
    rc, _, err = run_cli(
        capsys, "convert-checkpoint", "--input", str(junk), "--output", str(tmp_path / "afile" / "o")
    )
    assert rc == 2 and "--output" in one_error_line(err, "convert-checkpoint")
    rc, _, err = run_cli(
        capsys, "convert-checkpoint", "--input", str(junk), "--output", str(tmp_path / "o"), "--model", "tiny"
    )
    lines = err.splitlines()
    assert rc == 2 and f"reading {junk}" in lines[0]  # said before the read
    assert str(junk) in lines[-1] and not (tmp_path / "o").exists()


def test_finetune_without_base_warns_and_missing_text_embedding_names_the_fallback(tmp_path, capsys):
    from fp3.training.data import Collate
    from fp3.training.errors import TrainingDataError

    rc, _, err = run_cli(
        capsys, "finetune", "--manifest", str(tmp_path / "none.json"), "--out", str(tmp_path / "r")
    )
    assert rc != 0 and "without --base" in err and "randomly initialised" in err
    with pytest.raises(TrainingDataError, match="fp3.model.language:zero_embedding"):
        Collate(("wrist",))([{}])


def test_run_refuses_a_record_dir_that_is_a_file(tmp_path, capsys):
    (tmp_path / "afile").write_text("keep")
    rc, _, err = run_cli(capsys, "run", "--scripted", "--record-dir", str(tmp_path / "afile"), "--no-viewer")
    assert rc == 2 and "--record-dir" in one_error_line(err, "run")
    assert (tmp_path / "afile").read_text() == "keep"


def test_check_device_accepts_what_exists_and_names_what_does_not():
    import torch

    from fp3.model.device import DeviceError, check_device

    assert check_device("cpu") == torch.device("cpu")
    assert check_device(None).type == ("cuda" if torch.cuda.is_available() else "cpu")
    if torch.cuda.is_available():
        assert check_device("cuda:0") == torch.device("cuda:0")
    else:
        with pytest.raises(DeviceError, match="--device cuda: no CUDA GPU"):
            check_device("cuda")
    with pytest.raises(DeviceError, match="--device gpu0: not a torch device"):
        check_device("gpu0")
