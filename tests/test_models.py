"""Models: stand-ins are closed, plausible and centred; CAD files are scaled to mm; open meshes are refused."""

from pathlib import Path

import numpy as np
import pytest
import trimesh
import yaml

from matting_render.config import load_config, parse_config
from matting_render.dataset import models
from matting_render.errors import InputError

CONFIGS = Path(__file__).resolve().parent.parent / "configs" / "datasets"


@pytest.mark.parametrize("name,lo,hi", [("ball_0", 40, 90), ("bottle_1", 150, 260), ("cup_0", 80, 160),
                                        ("mug_2", 90, 170), ("heart_0", 60, 130), ("tree_0", 90, 160)])
def test_stand_ins_closed_and_plausible(name, lo, hi):
    m, revolved = models.procedural(name)
    assert m.is_watertight and m.is_winding_consistent and m.volume > 0
    assert lo <= models.diameter(m.vertices) <= hi
    assert revolved == (name.split("_")[0] in ("ball", "bottle", "cup", "tree"))
    # deterministic: the same name gives the same mesh; another variant differs
    assert np.array_equal(m.vertices, models.procedural(name)[0].vertices)


def test_vessels_have_walls():
    """A cup is hollow: its volume is far below that of its filled outline."""
    for name in ("cup_0", "mug_0", "bottle_0"):
        m, _ = models.procedural(name)
        ext = m.extents
        assert m.volume < 0.5 * np.pi * (ext[1] / 2) ** 2 * ext[2], name


def test_write_models_bop(tmp_path):
    cfg = load_config(CONFIGS / "demo.yaml")
    ms = models.write_models(cfg, tmp_path)
    info = __import__("json").loads((tmp_path / "models" / "models_info.json").read_text())
    assert list(info) == ["1", "2"]
    for m in ms:
        mesh = trimesh.load(tmp_path / "models" / f"obj_{m.obj_id:06d}.ply", process=False)
        lo, hi = mesh.bounds
        assert np.allclose((lo + hi) / 2, 0, atol=1e-4)
        i = info[str(m.obj_id)]
        assert set(i) >= {"diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z"}
        assert np.isclose(i["min_x"], lo[0], atol=1e-4) and np.isclose(i["size_z"], hi[2] - lo[2], atol=1e-4)
        assert all(isinstance(v, float) for k, v in i.items() if not k.startswith("sym"))
    assert info["1"]["symmetries_continuous"] == [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]  # bottle
    assert "symmetries_continuous" not in info["2"]                                            # mug
    objs = yaml.safe_load((tmp_path / "models" / "objects.yaml").read_text())
    assert objs[1]["name"] == "bottle_0" and objs[2]["ior"] == 1.5


def _demo_with(objects, tmp_path, units="mm"):
    data = yaml.safe_load((CONFIGS / "demo.yaml").read_text())
    data["objects"] = objects
    data["model_units"] = units
    return parse_config(data, tmp_path / "c.yaml")


def test_cad_units_and_declared_symmetry(tmp_path):
    box = trimesh.creation.box(extents=[0.1, 0.05, 0.02])  # metres
    box.apply_translation([1, 2, 3])
    box.export(tmp_path / "box.obj")
    sym = [[-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
    cfg = _demo_with([{"name": "box_0", "file": "box.obj", "symmetries_discrete": [sym]}], tmp_path, "m")
    (m,) = models.write_models(cfg, tmp_path / "out")
    assert np.allclose(m.mesh.extents, [100, 50, 20]) and np.allclose(m.mesh.bounds.sum(0), 0)
    info = __import__("json").loads((tmp_path / "out" / "models" / "models_info.json").read_text())
    assert info["1"]["symmetries_discrete"] == [sum(sym, [])]
    assert np.isclose(info["1"]["diameter"], np.linalg.norm([100, 50, 20]))


def test_declared_continuous_symmetry_reaches_models_info(tmp_path):
    """A CAD glass declares its axis (normalised on read); a stand-in's default can be overridden."""
    trimesh.creation.cylinder(radius=30, height=100).export(tmp_path / "glass.ply")
    cfg = _demo_with([{"name": "glass_0", "file": "glass.ply",
                       "symmetries_continuous": [{"axis": [0, 0, 2]}]},
                      {"name": "bottle_0", "symmetries_continuous": []}], tmp_path)
    models.write_models(cfg, tmp_path / "out")
    info = __import__("json").loads((tmp_path / "out" / "models" / "models_info.json").read_text())
    assert info["1"]["symmetries_continuous"] == [{"axis": [0.0, 0.0, 1.0], "offset": [0, 0, 0]}]
    assert "symmetries_continuous" not in info["2"]


@pytest.mark.parametrize("sym,needle", [([{"axis": [0, 0, 0]}], "axis: must not be the zero vector"),
                                        ([{"axis": [0, 1]}], "axis: expected 3 numbers"),
                                        ([{"offset": [0, 0, 0]}], "expected {axis: [x, y, z]}"),
                                        ({"axis": [0, 0, 1]}, "expected a list")])
def test_bad_continuous_symmetry_one_line(tmp_path, sym, needle):
    with pytest.raises(InputError, match=r"objects\[0\]\.symmetries_continuous") as e:
        _demo_with([{"name": "bottle_0", "symmetries_continuous": sym}], tmp_path)
    assert needle in str(e.value) and "\n" not in str(e.value)


def test_open_mesh_refused(tmp_path):
    box = trimesh.creation.box(extents=[10, 10, 10])
    open_box = trimesh.Trimesh(box.vertices, box.faces[:-2])
    open_box.export(tmp_path / "open.ply")
    cfg = _demo_with([{"name": "open_0", "file": "open.ply"}], tmp_path)
    with pytest.raises(InputError, match="not watertight"):
        models.build_models(cfg)


def test_unknown_stand_in(tmp_path):
    cfg = _demo_with(["teapot_0"], tmp_path)
    with pytest.raises(InputError, match="no file and no stand-in recipe"):
        models.build_models(cfg)
