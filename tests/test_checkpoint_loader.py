"""The one checkpoint loader of ``fp3 demo``, ``fp3 eval`` and ``fp3 run`` (fp3/commands/_checkpoint.py)."""

from __future__ import annotations

import io

import numpy as np
import pytest

from fp3.checkpoints import shipped_checkpoint
from fp3.commands import _checkpoint
from fp3.commands._checkpoint import (
    BAD_INPUT,
    UNAVAILABLE,
    ZERO_LANGUAGE_WARNING,
    CheckpointOptionError,
    checkpoint_path,
    load_checkpoint_policy,
)


def test_checkpoint_path_resolves_the_shipped_default_and_refuses_the_rest(tmp_path):
    assert checkpoint_path("", command="demo", shipped_default=True) == shipped_checkpoint()
    given = tmp_path / "ck"
    given.mkdir()
    assert checkpoint_path(str(given), command="demo", shipped_default=True) == given
    with pytest.raises(CheckpointOptionError) as e:
        checkpoint_path("", command="run", otherwise="--scripted")
    assert e.value.status == BAD_INPUT and str(e.value) == "fp3 run: give --checkpoint PATH (or --scripted)"
    with pytest.raises(CheckpointOptionError) as e:
        checkpoint_path(str(tmp_path / "nothing"), command="eval")
    assert e.value.status == BAD_INPUT
    assert str(e.value) == f"fp3 eval: checkpoint {tmp_path / 'nothing'}: no such file or folder"


def test_the_shipped_checkpoint_loads_with_a_zero_language_fallback():
    err = io.StringIO()
    loaded = load_checkpoint_policy(shipped_checkpoint(), command="eval", device="cpu", seed=7, stderr=err)
    assert loaded.language == "zero" and loaded.name == "FP3 clean_table_twin"
    lang = loaded.policy.lang_embedding
    assert lang.shape == (loaded.policy.policy.cfg.lang_dim,) and not np.any(lang)
    assert loaded.policy.seed == 7 and str(loaded.policy.policy.device) == "cpu"
    lines = err.getvalue().splitlines()
    assert lines == [ZERO_LANGUAGE_WARNING, f"[eval] loading the checkpoint {shipped_checkpoint()} ..."]
    # asked for: no warning
    err = io.StringIO()
    loaded = load_checkpoint_policy(
        shipped_checkpoint(), command="demo", device="cpu", zero_language=True, stderr=err
    )
    assert loaded.language == "zero" and "WARNING" not in err.getvalue()


def test_without_the_fallback_no_language_is_refused_as_unavailable():
    with pytest.raises(CheckpointOptionError) as e:
        load_checkpoint_policy(
            shipped_checkpoint(),
            command="run",
            device="cpu",
            zero_language_fallback=False,
            stderr=io.StringIO(),
        )
    assert e.value.status == UNAVAILABLE
    assert str(e.value).startswith("fp3 run: no way to embed the instruction")
    assert "--language-cache" in str(e.value)


def test_a_broken_checkpoint_is_bad_input_and_a_bad_device_is_refused_before_the_load(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointOptionError) as e:
        load_checkpoint_policy(tmp_path / "empty", command="eval", device="cpu", stderr=io.StringIO())
    assert e.value.status == BAD_INPUT
    assert str(e.value) == f"fp3 eval: checkpoint {tmp_path / 'empty'}: missing model.safetensors"
    (tmp_path / "junk.pth").write_bytes(b"not a torch file")
    with pytest.raises(CheckpointOptionError) as e:
        load_checkpoint_policy(tmp_path / "junk.pth", command="eval", device="cpu", stderr=io.StringIO())
    assert e.value.status == BAD_INPUT and f"{tmp_path / 'junk.pth'}" in str(e.value)
    from fp3.model.device import DeviceError

    err = io.StringIO()
    with pytest.raises(DeviceError, match="--device bogus"):
        load_checkpoint_policy(shipped_checkpoint(), command="eval", device="bogus", stderr=err)
    assert "loading" not in err.getvalue()


def test_demo_eval_and_run_all_load_through_it(tmp_path, monkeypatch, capsys):
    calls = []

    def refuse(path, **kw):
        calls.append((path, kw))
        raise CheckpointOptionError(f"fp3 {kw['command']}: sentinel", status=UNAVAILABLE)

    monkeypatch.setattr(_checkpoint, "load_checkpoint_policy", refuse)
    from fp3.commands import demo, run
    from fp3.commands import eval as eval_cmd

    ck = tmp_path / "ck"
    ck.mkdir()
    assert demo.main(demo.Config(headless=True)) == UNAVAILABLE
    ev = eval_cmd.Config(checkpoint=str(ck), out=str(tmp_path / "ev"), language_cache="L")
    assert eval_cmd.main(ev) == UNAVAILABLE
    assert run.main(run.Config(checkpoint=str(ck), viewer=False, zero_language=True)) == UNAVAILABLE
    assert run.main(run.Config(robot="franka", checkpoint=str(ck))) == 2  # no site config: refused before
    err = capsys.readouterr().err.splitlines()
    said = [x for x in err if "sentinel" in x]
    assert said == ["fp3 demo: sentinel", "fp3 eval: sentinel", "fp3 run: sentinel"]
    (demo_path, demo_kw), (eval_path, eval_kw), (run_path, run_kw) = calls
    assert demo_path == shipped_checkpoint() and demo_kw["zero_language"] is True
    assert eval_path == ck and eval_kw["language_cache"] == "L"
    assert eval_kw.get("zero_language_fallback", True) is True
    assert run_path == ck and run_kw["zero_language"] is True and run_kw["zero_language_fallback"] is True


@pytest.mark.parametrize(
    ("content", "words"),
    [
        ({"foo": 1, "bar": 2}, "keys {bar, foo}"),
        ({"module": {"blocks.0.weight": None}}, "keys {module}"),
        ({"model": {"weights": {}}}, "keys {model}"),
        ([1, 2, 3], "it is a list"),
    ],
)
def test_convert_checkpoint_refuses_an_unknown_file_before_building_a_model(
    tmp_path, capsys, monkeypatch, content, words
):
    """Issue 26: any dict that was not a released FP3 checkpoint was taken for Uni3D: a file with keys
    {foo, bar} cost 37 s (the large model built) and then listed 486 missing keys. It is told by its keys
    now, before any model is built, and refused in one line naming them."""
    import torch

    import fp3.model
    from fp3.cli import main

    def no_model(*a, **k):
        raise AssertionError("a model was built for a file that is no checkpoint")

    monkeypatch.setattr(fp3.model, "FP3Model", no_model)
    monkeypatch.setattr("fp3.model.checkpoint.FP3Model", no_model, raising=False)
    path = tmp_path / "weights.pt"
    torch.save(content, path)
    rc = main(
        ["convert-checkpoint", "--input", str(path), "--output", str(tmp_path / "out"), "--model", "tiny"]
    )
    err = capsys.readouterr().err
    last = err.strip().splitlines()[-1]
    assert rc == 2 and "Traceback" not in err, err
    assert last.startswith("fp3 convert-checkpoint: ") and str(path) in last and words in last, last
    assert "neither a released FP3 checkpoint" in last and "building the" not in err
    assert not (tmp_path / "out").exists()


def test_convert_checkpoint_kind_uni3d_refuses_a_released_file(tmp_path, capsys):
    import torch

    from fp3.cli import main

    path = tmp_path / "fp3.pth"
    torch.save({"model": {"nets": {"w": torch.zeros(2)}}}, path)
    rc = main(
        ["convert-checkpoint", "--input", str(path), "--output", str(tmp_path / "o"), "--kind", "uni3d"]
    )
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert rc == 2 and "--kind uni3d, but the file is a released FP3 checkpoint" in last
