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
    assert loaded.language == "zero" and loaded.name == "FP3 clean_table_tiny"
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
