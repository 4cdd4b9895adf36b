"""The one BOP reader: instance records, the mask rule, mattes read back exactly, scene JSONs round trip, and one
clear error per kind of broken dataset."""
import json
import shutil

import numpy as np
import pytest
from bop_fixture import write_fixture

from matting_render import bop, io
from matting_render.errors import InputError


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return write_fixture(tmp_path_factory.mktemp("bop") / "ds", n_images=4, n_objects=2)


def test_instances_carry_pose_camera_size_and_paths(root):
    insts = bop.instances(root)
    assert [(i.split, i.im_id, i.gt_index, i.obj_id) for i in insts] == [("train_pbr", k, 0, k % 2 + 1)
                                                                          for k in range(4)]
    gt = json.loads((root / "train_pbr/000000/scene_gt.json").read_text())["2"][0]
    i = insts[2]
    assert np.array_equal(i.R, np.reshape(gt["cam_R_m2c"], (3, 3))) and np.array_equal(i.t, gt["cam_t_m2c"])
    assert (i.width, i.height) == (128, 96) and i.K[0, 0] == 220.0 and i.depth_scale == 0.1
    assert i.name == "train_pbr/000000/000002_000000" and i.visib_fract == 1.0
    assert i.path("flow") == root / "train_pbr/000000/flow/000002_000000.exr"
    assert i.path("rgb") == root / "train_pbr/000000/rgb/000002.png"
    assert all(i.path(k).is_file() for k in bop.MAP_DIRS)
    assert [j.obj_id for j in bop.instances(root, obj_ids=[2])] == [2, 2]
    assert len(bop.instances(root, images=3)) == 3


def test_matte_reads_back_what_was_written(root):
    i = bop.instances(root)[1]
    flow, valid = io.read_flow_exr(i.path("flow"))
    m = bop.read_matte(i)
    assert np.array_equal(m.flow, flow) and np.array_equal(m.valid, valid)
    assert np.array_equal(m.rho, io.read_gray_exr(i.path("rho")))
    assert np.array_equal(m.mask, io.read_image(i.path("mask")) == 255)
    xyz = bop.read_xyz(i)
    assert xyz.shape == (96, 128, 3) and np.all(xyz[~m.mask] == 0)
    assert np.allclose(bop.read_depth_mm(i)[m.mask].min(), 360, atol=60)


def test_one_mask_rule_for_8_and_16_bit(tmp_path):
    a = np.array([[0, 127, 128, 255]], np.uint8)
    io.write_png(tmp_path / "m8.png", a)
    io.write_png(tmp_path / "m16.png", a.astype(np.uint16) * 257)
    assert bop.read_mask(tmp_path / "m8.png").tolist() == [[False, False, True, True]]
    assert bop.read_mask(tmp_path / "m16.png").tolist() == [[False, False, True, True]]


def test_scene_jsons_round_trip(tmp_path):
    rec = {"scene_gt": [{"cam_R_m2c": list(np.eye(3).ravel()), "cam_t_m2c": [0, 0, 500.0], "obj_id": 3}],
           "scene_gt_info": [{"visib_fract": 0.5}], "scene_camera": {"cam_K": list(np.eye(3).ravel())},
           "scene_rfa": [{"obj_id": 3, "ior": 1.5}]}
    d = tmp_path / "test" / "000007"
    bop.write_scene_jsons(d, {4: rec, 10: rec})
    s = bop.read_split(tmp_path, "test")[7]
    assert sorted(s.gt) == [4, 10] and s.gt[10] == rec["scene_gt"] and s.rfa[4] == rec["scene_rfa"]
    assert s.gt_info[4][0]["visib_fract"] == 0.5 and np.array_equal(s.K(10), np.eye(3))


def test_image_size_falls_back_to_the_rgb_image(root, tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(root, ds)
    io.write_json(ds / "camera.json", {"fx": 220.0})
    assert (bop.instances(ds)[0].width, bop.instances(ds)[0].height) == (128, 96)


def test_names_and_ids(root):
    assert bop.object_names(root) == {1: "wedge_0", 2: "wedge_1"}
    assert bop.resolve_obj_ids(root, ["wedge_1", "1"]) == [1, 2]
    with pytest.raises(InputError, match="unknown object 'teapot'"):
        bop.resolve_obj_ids(root, ["teapot"])


def test_annotate_takes_object_names_as_ids(root):
    """annotate --obj, as pack, train, evaluate and predict: an id, obj_000002 or a name select the same instances."""
    from matting_render.dataset.annotate import select

    picked = [{i.obj_id for i in select(root, "train_pbr", [spec], None)} for spec in ("wedge_1", "2", "obj_000002")]
    assert picked == [{2}, {2}, {2}]
    with pytest.raises(InputError, match=r"unknown object 'teapot': there are 1 \(wedge_0\), 2 \(wedge_1\)"):
        select(root, "train_pbr", ["teapot"], None)


def test_broken_datasets_are_refused_naming_the_file(root, tmp_path):
    with pytest.raises(InputError, match="split folder not found"):
        bop.instances(root, "test")
    ds = tmp_path / "broken"
    shutil.copytree(root, ds)
    gt_path = ds / "train_pbr/000000/scene_gt.json"
    gt = json.loads(gt_path.read_text())
    del gt["1"][0]["cam_t_m2c"]
    gt_path.write_text(json.dumps(gt))
    with pytest.raises(InputError, match="missing field 'cam_t_m2c'") as e:
        bop.instances(ds)
    assert str(gt_path) in str(e.value) and "image 1 instance 0" in str(e.value)
    gt_path.write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        bop.instances(ds)
    shutil.copy(root / "train_pbr/000000/scene_gt.json", gt_path)
    (ds / "train_pbr/000000/scene_rfa.json").write_text(json.dumps({"0": [], "1": [], "2": [], "3": []}))
    with pytest.raises(InputError, match="image 0: 0 entries, scene_gt.json has 1"):
        bop.instances(ds)
    (ds / "train_pbr/000000/scene_rfa.json").unlink()
    io.write_png(ds / "train_pbr/000000/mask/000000_000000.png", np.zeros((10, 10), np.uint8))
    with pytest.raises(InputError, match="size 10x10 differs from the image's 128x96"):
        bop.read_matte(bop.instances(ds)[0])
