"""The output-map table: every row's writer and panel exist, the lists that follow from it, and the writers'
files read back through bop."""
import numpy as np

from matting_render import bop, io, maps
from matting_render.dataset import annotate, instance_files
from matting_render.dataset.instance_files import Passes, write_maps
from matting_render.matte.files import Matte
from matting_render.tools import viz


def test_every_row_names_a_writer_and_a_panel_drawing_that_exist():
    assert len(maps.BY_NAME) == len(maps.MAPS)
    for m in maps.MAPS:
        assert callable(getattr(instance_files, m.writer)), m.name
        assert m.suffix in (".png", ".exr") and (m.panel is None or m.panel in viz.PANEL_DRAW), m.name
        assert m.per_instance or not m.annotate, f"{m.name}: annotate writes per-instance files only"


def test_the_lists_that_follow_from_the_table_are_as_before():
    assert bop.MAP_DIRS == ("rgb", "depth", "flow", "rho", "mask", "mask_visib", "xyz")
    assert annotate.OUTPUTS == ("flow", "rho", "xyz", "mask_matte")
    assert viz.PANELS == ("rgb", "flow", "rho", "mask", "mask_visib", "xyz")
    for m in maps.MAPS:
        assert bop.map_path("s", m.name, 3, 1 if m.per_instance else None).name == (
            f"000003_000001{m.suffix}" if m.per_instance else f"000003{m.suffix}")


def test_writers_files_read_back(tmp_path):
    h, w = 6, 8
    index = np.zeros((h, w), np.int16)
    index[1:4, 2:6] = 1
    pos = np.dstack([np.full((h, w), 1.0), np.full((h, w), 2.0), np.full((h, w), 500.0)]).astype(np.float32)
    raw = {"rgb": np.full((h, w, 3), 0.5, np.float32), "index": index, "position": pos}
    t = np.array([0.0, 0.0, 490.0])
    p = Passes(raw, 0, np.eye(3), t, tmp_path)
    flow = np.zeros((h, w, 2), np.float32)
    flow[index > 0] = (1.5, -2.0)
    p.__dict__["matte"] = Matte(flow, np.ones((h, w), bool), np.full((h, w), 0.25, np.float32), index > 0)
    d = tmp_path / "000000"
    write_maps(maps.MAPS, lambda m: bop.map_path(d, m.name, 0, 0 if m.per_instance else None), p)
    assert all(bop.map_path(d, m.name, 0, 0 if m.per_instance else None).is_file() for m in maps.MAPS)
    assert np.array_equal(bop.read_mask(bop.map_path(d, "mask", 0, 0)), index > 0)
    assert np.array_equal(bop.read_mask(bop.map_path(d, "mask_matte", 0, 0)), index > 0)
    fl, valid = io.read_flow_exr(bop.map_path(d, "flow", 0, 0))
    assert np.array_equal(fl, flow) and valid.all()
    xyz = io.read_exr(bop.map_path(d, "xyz", 0, 0))
    assert np.allclose(xyz["B"][index > 0], 10.0) and (xyz["B"][index == 0] == 0).all()
    assert (io.read_image(bop.map_path(d, "depth", 0), rgb=False)[index > 0] == 5000).all()
