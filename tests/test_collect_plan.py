"""Collection plans (TOML), their twin variations, and the ``fp3 collect`` command's plain errors."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import mujoco
import numpy as np
import pytest

from fp3.cli import main as cli
from teleop.plan import DEFAULT_TWIN_VARIATIONS, PlanError, TwinVariation, load_plan, parse_plan
from teleop.session import twin_edit_spec, twin_scene_config

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "plan.example.toml"


def test_example_plan_is_fp3s_8_by_10():
    plan = load_plan(EXAMPLE)
    assert len(plan.scenes) == 8 and plan.demos_per_scene == 10 and plan.total_demos == 80
    assert len({s.object_id for s in plan.scenes}) == 8
    assert plan.instruction == "pick up the ball"
    last = plan.scenes[-1]
    assert last.twin.object_shape == "box" and last.twin.container and last.twin.object_size == 0.028


def test_defaults_give_8_scenes_with_distinct_twin_variations():
    plan = parse_plan({"task": "t", "instruction": "do it"})
    assert [s.scene_id for s in plan.scenes] == [f"scene_{i:02d}" for i in range(1, 9)]
    assert plan.demos_per_scene == 10
    variations = {s.twin for s in plan.scenes}
    assert len(variations) == 8
    # diverse in the paper's sense: table colours, textures, lights, object shapes and colours all vary
    assert len({v.table_rgba for v in variations}) == 8
    assert {v.table_texture for v in variations} == {"plain", "checker", "grid"}
    assert {v.object_shape for v in variations} == {"sphere", "box", "cylinder"}
    assert len({v.object_rgba for v in variations}) == 8
    assert len({v.light for v in variations}) >= 6
    assert any(v.container for v in variations) and not all(v.container for v in variations)


def test_scene_twin_table_overrides_field_by_field():
    plan = parse_plan(
        {
            "task": "t",
            "instruction": "i",
            "scenes": [
                {"scene_id": "a", "object_id": "o", "twin": {"light": 1.2}},
            ],
        }
    )
    assert plan.scenes[0].twin == dataclasses.replace(DEFAULT_TWIN_VARIATIONS[0], light=1.2)


@pytest.mark.parametrize(
    "data,words",
    [
        ({"instruction": "i"}, "`task`"),
        ({"task": "t", "instruction": "i", "demos": 3}, "unknown field(s) ['demos']"),
        ({"task": "t", "instruction": "i", "demos_per_scene": 0}, "demos_per_scene"),
        ({"task": "t", "instruction": "i", "scenes": [{"scene_id": "a"}]}, "scenes[0].object_id"),
        (
            {
                "task": "t",
                "instruction": "i",
                "scenes": [{"scene_id": "a", "object_id": "b"}, {"scene_id": "a", "object_id": "c"}],
            },
            "appears more than once",
        ),
        (
            {
                "task": "t",
                "instruction": "i",
                "scenes": [{"scene_id": "7", "object_id": "b"}, {"scene_id": "007", "object_id": "c"}],
            },
            "the same DROID scene_id 7",
        ),
        (
            {
                "task": "t",
                "instruction": "i",
                "scenes": [{"scene_id": "a", "object_id": "b", "twin": {"object_shape": "torus"}}],
            },
            "scenes[0].twin.object_shape",
        ),
        (
            {
                "task": "t",
                "instruction": "i",
                "scenes": [{"scene_id": "a", "object_id": "b", "twin": {"table_rgba": [1, 0]}}],
            },
            "scenes[0].twin.table_rgba",
        ),
        (
            {
                "task": "t",
                "instruction": "i",
                "scenes": [{"scene_id": "a", "object_id": "b", "twin": {"object_size": 0.2}}],
            },
            "object_size",
        ),
    ],
)
def test_bad_plans_name_the_field(data, words):
    with pytest.raises(PlanError) as info:
        parse_plan(data, source="my_plan.toml")
    assert "my_plan.toml" in str(info.value) and words in str(info.value)


def test_bad_toml_and_missing_file_are_plain(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("task = \n")
    with pytest.raises(PlanError, match="bad.toml: not valid TOML"):
        load_plan(bad)
    with pytest.raises(PlanError, match="does not exist"):
        load_plan(tmp_path / "nope.toml")


def test_collect_cli_reports_plan_errors_and_bad_combinations(tmp_path, capsys):
    assert cli(["collect", "--plan", str(tmp_path / "nope.toml")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert cli(["collect", "--robot", "franka", "--teleop", "scripted", "--plan", str(EXAMPLE)]) == 2
    assert "use it with --robot sim" in capsys.readouterr().err
    assert cli(["collect", "--robot", "franka", "--teleop", "oculus", "--plan", str(EXAMPLE)]) == 3
    assert "needs --site" in capsys.readouterr().err


def test_collect_cli_with_the_quest_quits_cleanly_at_the_first_prompt(tmp_path, monkeypatch, capsys):
    import io
    import sys

    from fakes import oculus_reader as fake_oculus

    fake_oculus.load([])
    monkeypatch.setitem(sys.modules, "oculus_reader", fake_oculus)
    monkeypatch.setattr(sys, "stdin", io.StringIO(""))  # nobody at the keyboard: EOF answers "quit"
    root = tmp_path / "data"
    assert cli(["collect", "--teleop", "oculus", "--plan", str(EXAMPLE), "--root", str(root)]) == 0
    out = capsys.readouterr().out
    assert "total 0/80" in out and "run the same command to resume" in out
    assert fake_oculus.instances and not fake_oculus.instances[0].running  # the reader was opened and closed
    assert not (root / "success").exists()


def _compile(v: TwinVariation) -> mujoco.MjModel:
    from robot.sim.scene import build_spec

    spec = build_spec(twin_scene_config(v))
    twin_edit_spec(v)(spec)
    return spec.compile()


@pytest.mark.slow
def test_twin_variation_changes_the_model():
    v = TwinVariation(
        table_rgba=(0.2, 0.3, 0.4, 1),
        table_texture="checker",
        table_texture_rgba=(0.9, 0.9, 0.9, 1),
        light=1.2,
        object_shape="box",
        object_size=0.022,
        object_rgba=(0.1, 0.8, 0.2, 1),
        container=True,
    )
    m = _compile(v)
    ball = m.geom("ball")
    assert ball.type[0] == mujoco.mjtGeom.mjGEOM_BOX and np.allclose(ball.size, 0.022)
    assert np.allclose(ball.rgba, (0.1, 0.8, 0.2, 1))
    table = m.geom("table")
    assert table.matid[0] == m.material("fp3_table_mat").id
    tex = m.texture("fp3_table_tex")
    data = m.tex_data[tex.adr[0] : tex.adr[0] + tex.width[0] * tex.height[0] * tex.nchannel[0]]
    colours = {tuple(c) for c in data.reshape(-1, tex.nchannel[0])[:, :3]}
    assert (51, 76, 102) in colours and (229, 229, 229) in colours  # the two checker colours
    assert np.allclose(m.light("key").diffuse, 1.2)
    assert m.body("container").id > 0 and m.geom("container_bottom").id > 0
    m2 = _compile(TwinVariation(object_shape="cylinder", object_size=0.02))
    assert m2.geom("ball").type[0] == mujoco.mjtGeom.mjGEOM_CYLINDER
    with pytest.raises(KeyError):
        m2.body("container")
