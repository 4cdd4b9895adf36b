"""Contact sheets: one row of six panels per instance, crops inside the image, the command's output and errors."""
import numpy as np
from bop_fixture import write_fixture
from click.testing import CliRunner

from matting_render import bop
from matting_render.commands import viz_cmd
from matting_render.tools.viz import HEADER_PX, PANELS, contact_sheet, crop_box, instance_panels


def test_crop_box_is_square_padded_and_clipped():
    assert crop_box({"bbox_obj": [40, 30, 20, 10], "bbox_visib": [40, 30, 20, 10]}, 160, 120) == (36, 21, 64, 49)
    x0, y0, x1, y1 = crop_box({"bbox_obj": [150, 110, 30, 30], "bbox_visib": [-1, -1, -1, -1]}, 160, 120)
    assert (x1, y1) == (160, 120) and x0 < 150 and y0 < 110


def test_sheet_rows_and_panels(tmp_path):
    root = write_fixture(tmp_path / "ds", n_images=3, width=96, height=72)
    inst = bop.instances(root)[0]
    panels = instance_panels(inst, bop.read_models_info(root)[inst.obj_id], size=64)
    assert len(panels) == len(PANELS) and all(p.shape == (64, 64, 3) and p.dtype == np.uint8 for p in panels)
    rgb, flow, rho, mask = panels[:4]
    assert (rho[..., 0] == rho[..., 1]).all() and (mask > 0).any() and (mask == 0).any()
    assert len(np.unique(flow.reshape(-1, 3), axis=0)) > 20          # a colour-wheel picture, not a flat panel
    sheet = contact_sheet(root, max_instances=2, size=64)
    assert sheet.shape == (HEADER_PX + 2 * 68, 6 * 68 - 4, 3)        # a title row, then one row per instance
    assert contact_sheet(root, size=64).shape[0] == HEADER_PX + 3 * 68
    header = sheet[:HEADER_PX]
    for j in range(len(PANELS)):                                      # a title over every column
        assert (header[:, j * 68:j * 68 + 64] < 100).all(-1).sum() > 20
    key = header[:, PANELS.index("flow") * 68:][:, :HEADER_PX]        # the flow's colour key beside its title
    assert len(np.unique(key.reshape(-1, 3), axis=0)) > 50


def test_command_writes_the_sheet_and_refuses_an_empty_folder(tmp_path):
    root = write_fixture(tmp_path / "ds", n_images=2, width=96, height=72)
    res = CliRunner().invoke(viz_cmd, [str(root), "--out", str(tmp_path / "sheet.png")])
    assert res.exit_code == 0 and (tmp_path / "sheet.png").is_file() and "2 instance rows" in res.output
    from matting_render.cli import main
    (tmp_path / "empty").mkdir()
    res = CliRunner().invoke(main, ["viz", str(tmp_path / "empty")])
    assert res.exit_code == 2 and res.output.count("\n") == 1 and "no rendered instances" in res.output
