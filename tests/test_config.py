"""Dataset configs: the shipped ones load with the published cameras; bad keys and files are refused clearly."""
from pathlib import Path

import pytest
import yaml

from matting_render.config import load_config, parse_config
from matting_render.errors import InputError

CONFIGS = Path(__file__).resolve().parent.parent / "configs" / "datasets"


def test_tod_camera_and_objects():
    c = load_config(CONFIGS / "tod.yaml")
    assert (c.camera.width, c.camera.height) == (1280, 720)
    assert c.camera.K == [[675.617, 0, 632.118], [0, 675.617, 338.285], [0, 0, 1]]
    names = [o.name for o in c.objects]
    assert names == ["ball_0", "bottle_0", "bottle_1", "bottle_2", "cup_0", "cup_1"] + \
        [f"mug_{i}" for i in range(7)] + ["heart_0", "tree_0"]
    assert c.render.ior == 1.5


def test_trans32k6d_and_demo():
    t = load_config(CONFIGS / "trans32k6d.yaml")
    assert (t.camera.width, t.camera.height, t.camera.fx, t.camera.cx, t.camera.cy) == (640, 480, 568, 320, 240)
    assert len(t.objects) == 10
    d = load_config(CONFIGS / "demo.yaml")
    assert len(d.objects) == 2 and d.camera.width <= 160
    for c in (t, d):
        seeds = [s.seed for s in c.splits.values()]
        assert len(set(seeds)) == len(seeds)


def _base():
    return yaml.safe_load((CONFIGS / "demo.yaml").read_text())


def test_unknown_key_names_file_and_key(tmp_path):
    data = _base()
    data["scene"]["distanse_mm"] = [1, 2]
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump(data))
    with pytest.raises(InputError) as e:
        load_config(p)
    assert str(p.resolve()) in str(e.value) and "distanse_mm" in str(e.value)
    data = _base()
    data["colour"] = 3
    with pytest.raises(InputError, match="unknown key 'colour'"):
        parse_config(data, tmp_path / "x.yaml")


def test_bad_values(tmp_path):
    for section, key, value, msg in [("scene", "rotation", "spin", "expected one of"),
                                     ("scene", "distance_mm", [600, 400], "min 600.0 > max 400.0"),
                                     ("render", "rgb_samples", 0, ">= 1"),
                                     ("render", "denoise", "yes", "true or false"),
                                     ("render", "rho_estimator", "exact", "expected one of"),
                                     ("render", "rho_noise_threshold", -0.1, ">= 0"),
                                     ("render", "stack_frames", 1, "true or false")]:
        data = _base()
        data[section][key] = value
        with pytest.raises(InputError, match=msg):
            parse_config(data, tmp_path / "x.yaml")
    data = _base()
    data["splits"]["test"]["seed"] = data["splits"]["train_pbr"]["seed"]
    with pytest.raises(InputError, match="seeds must differ"):
        parse_config(data, tmp_path / "x.yaml")


def test_missing_model_file(tmp_path):
    data = _base()
    data["objects"] = [{"name": "bottle_0", "file": "nothere.ply"}]
    with pytest.raises(InputError, match="model file of object 'bottle_0' not found"):
        parse_config(data, tmp_path / "x.yaml")


def test_models_dir_override(tmp_path):
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "b.ply").write_text("ply\n")
    data = _base()
    data["objects"] = [{"name": "bottle_0", "file": "b.ply"}]
    p = tmp_path / "c.yaml"
    p.write_text(yaml.safe_dump(data))
    with pytest.raises(InputError):
        load_config(p)  # b.ply is not beside the config
    c = load_config(p, models_dir=tmp_path / "m")
    assert c.objects[0].file == str((tmp_path / "m" / "b.ply").resolve())


def test_impossible_screen_depth_is_refused_when_read(tmp_path):
    data = _base()
    data["scene"].update(distance_mm=[400, 700], screen_depth_mm=400)
    with pytest.raises(InputError, match="scene.screen_depth_mm: 400.0 mm is not behind the objects") as e:
        parse_config(data, tmp_path / "x.yaml")
    assert "\n" not in str(e.value)
    data["scene"]["screen_depth_mm"] = 900   # behind the farthest centre: possible
    assert parse_config(data, tmp_path / "x.yaml").scene.screen_depth_mm == 900.0


def test_shared_validators_serve_the_dataset_config(tmp_path):
    data = _base()
    data["scene"]["min_visible_fraction"] = float("nan")
    with pytest.raises(InputError, match="scene.min_visible_fraction: expected a finite number"):
        parse_config(data, tmp_path / "x.yaml")


def test_tabletop_configs_and_their_camera_ranges(tmp_path):
    for name in ("tod_tabletop", "trans32k6d_tabletop"):
        c = load_config(CONFIGS / f"{name}.yaml")
        assert c.scene.kind == "tabletop" and c.scene.objects_per_image[0] >= 2 and c.scene.distractors[1] >= 1
    for key, value, msg in [("elevation_deg", [30, 100], r"elevation_deg: \[30.0, 100.0\] is outside"),
                            ("drop_area_mm", 900, "reaches beyond the table"),
                            ("kind", "garden", "expected one of")]:
        data = _base()
        data["scene"].update(kind="tabletop", table_half_mm=500)
        data["scene"][key] = value
        with pytest.raises(InputError, match=msg):
            parse_config(data, tmp_path / "x.yaml")


def test_tabletop_asset_folders_resolve_and_must_hold_files(tmp_path):
    """scene.*_dir keys: relative to the config, a folder with at least one file of its kind; else one line naming
    the key."""
    (tmp_path / "tex").mkdir()
    (tmp_path / "tex" / "wood.jpg").write_bytes(b"")
    (tmp_path / "empty").mkdir()
    data = _base()
    data["scene"].update(kind="tabletop", table_half_mm=500, table_textures_dir="tex", walls=True)
    c = parse_config(data, tmp_path / "x.yaml")
    assert c.scene.table_textures_dir == str((tmp_path / "tex").resolve()) and c.scene.walls
    for key, value, msg in [("hdri_dir", "empty", r"scene.hdri_dir: no .hdr/.exr files in the folder"),
                            ("distractors_dir", "nowhere", "scene.distractors_dir is not a folder"),
                            ("table_textures_dir", 3, "scene.table_textures_dir: expected")]:
        bad = _base()
        bad["scene"].update(kind="tabletop", table_half_mm=500, **{key: value})
        with pytest.raises(InputError, match=msg) as e:
            parse_config(bad, tmp_path / "x.yaml")
        assert "\n" not in str(e.value)


def test_resume_accepts_keys_added_later_at_their_defaults(tmp_path):
    """A dataset rendered before scene.walls / scene.hdri_strength existed resumes; one whose fingerprint holds
    another value for a key is refused, naming the config."""
    import dataclasses
    import json

    from matting_render.dataset.writer import _check, _start

    cfg = load_config(CONFIGS / "demo.yaml")
    out = tmp_path / "ds"
    out.mkdir()
    _start(cfg, out, _check(cfg, out), alone=True)
    fp_path = out / "render_config.json"
    fp = json.loads(fp_path.read_text())
    for key in ("walls", "hdri_strength", "floor", "textures"):
        del fp["scene"][key]
    fp_path.write_text(json.dumps(fp))
    _check(cfg, out)              # an older screen dataset: accepted (the tabletop-only keys do not count)
    fp["scene"]["kind"] = "tabletop"
    cfg = dataclasses.replace(cfg, scene=dataclasses.replace(cfg.scene, kind="tabletop"))
    fp_path.write_text(json.dumps(dict(fp, scene=dict(fp["scene"], walls=True, floor=True, textures="bank"))))
    _check(cfg, out)              # a tabletop dataset without hdri_strength (added later, its default unchanged)
    fp_path.write_text(json.dumps(fp))     # walls, floor, textures missing: before the room (none of them)
    with pytest.raises(InputError, match="holds a dataset rendered with another config") as e:
        _check(cfg, out)                          # with or without --resume
    assert "demo.yaml" in str(e.value)


def test_one_matte_recipe_for_render_annotate_and_the_blender_job():
    """The dataset config, annotate's options and the Blender job hold one frozen MatteRecipe: its fields are the
    config's `render:` keys (flat, in render_config.json's order) and annotate's command-line options."""
    import dataclasses

    from click.testing import CliRunner

    from matting_render.cli import main
    from matting_render.config import RenderConfig
    from matting_render.dataset.annotate import Options
    from matting_render.matte.recipe import MatteRecipe
    from matting_render.render.jobs import MatteView

    cfg = load_config(CONFIGS / "demo.yaml")
    assert cfg.render.matte == MatteRecipe(rho_samples=1024, code_margin=32)
    keys = list(cfg.to_dict()["render"])
    assert keys[6:12] == [f.name for f in dataclasses.fields(MatteRecipe)] and "crease_deg" in keys[12:]
    assert RenderConfig().matte == Options().recipe == MatteView("", [], [], [], 1, 1, "", 1.0).recipe
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.render.matte.rho_samples = 1
    help_text = CliRunner().invoke(main, ["annotate", "--help"]).output
    for f in dataclasses.fields(MatteRecipe):
        assert "--" + f.name.replace("_", "-") in help_text
    assert set(Options().settings()) >= {f.name for f in dataclasses.fields(MatteRecipe)}


# ------------------------------------------------------------------------------------------------ the config tree
def test_a_dataset_config_starts_from_its_base_and_takes_set_overrides_at_any_depth():
    tod, table = load_config(CONFIGS / "tod.yaml"), load_config(CONFIGS / "tod_tabletop.yaml")
    assert table.camera == tod.camera and table.objects == tod.objects      # from the base
    assert table.scene.kind == "tabletop" and table.render.rgb_samples == 8  # its own
    c = load_config("tod", overrides=["splits.test.views=3", "scene.distance_mm=[300, 400]", "camera.width=640"])
    assert c.splits["test"].views == 3 and tuple(c.scene.distance_mm) == (300.0, 400.0) and c.camera.width == 640
    for bad, says in (("camera.width=-1", "camera.width: must be >= 1"), ("camera.widht=5", "unknown key 'widht'"),
                      ("render.ior=nan", "render.ior"), ("camera.width.px=5", "not a section"),
                      ("camera=5", "SECTION.KEY=VALUE")):
        with pytest.raises(InputError) as e:
            load_config("tod", overrides=[bad])
        assert e.value.path == f"--set {bad}" and says in e.value.problem


def test_stock_configs_resolve_by_name_and_by_the_old_paths(tmp_path):
    from matting_render.config_tree import STOCK, resolve_config

    assert resolve_config("tod", "dataset") == STOCK["dataset"] / "tod.yaml"
    assert resolve_config("configs/demo.yaml", "dataset") == STOCK["dataset"] / "demo.yaml"
    assert resolve_config("reflow6d_cpu", "train") == STOCK["train"] / "reflow6d_cpu.yaml"
    mine = tmp_path / "tod.yaml"
    mine.write_text("name: mine\n")
    assert resolve_config(mine, "dataset") == mine                  # a file wins over a stock name
    assert resolve_config(tmp_path / "x" / "demo.yaml", "dataset") == tmp_path / "x" / "demo.yaml"
    with pytest.raises(InputError, match="config file not found"):
        load_config("no_such_config")


def test_base_cycles_are_refused(tmp_path):
    (tmp_path / "a.yaml").write_text("base: b.yaml\nname: a\n")
    (tmp_path / "b.yaml").write_text("base: a.yaml\n")
    with pytest.raises(InputError, match="base: cycle"):
        load_config(tmp_path / "a.yaml")


def test_annotate_set_takes_the_keys_it_shares_with_a_dataset_config():
    from matting_render.dataset.annotate import Options, options_with_overrides

    o = options_with_overrides(Options(), ["render.rho_samples=32", "render.ior=1.45", "scene.screen_offset_mm=120"])
    assert (o.recipe.rho_samples, o.ior, o.screen_offset_mm) == (32, 1.45, 120.0)
    for bad, says in (("render.rho_samples=0", "must be >= 1"), ("render.ior=nan", "render.ior"),
                      ("scene.screen_offset_mm=-1", "must be > 0"), ("train.lr=1", "annotate takes")):
        with pytest.raises(InputError) as e:
            options_with_overrides(Options(), [bad])
        assert e.value.path == f"--set {bad}" and says in e.value.problem
