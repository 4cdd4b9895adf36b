"""scene_gt_coco.json (matting_render/dataset/coco.py): the BOP toolkit's COCO format, read by pycocotools as a
detector's data loader reads it. The rendered dataset's files are checked in test_dataset.py."""
import json
import shutil

import numpy as np
from bop_fixture import write_fixture
from pycocotools import mask as coco_mask
from pycocotools.coco import COCO

from matting_render import bop
from matting_render.dataset.coco import COCO_FILE, bbox, rle, write_split_coco


def test_rle_and_box_round_trip_through_pycocotools():
    """Every mask, the empty, the full and those starting or ending with the object, decodes to itself."""
    rng = np.random.default_rng(0)
    masks = [np.zeros((3, 4), bool), np.ones((3, 4), bool), np.eye(5, dtype=bool)]
    masks += [rng.random(tuple(rng.integers(1, 30, 2))) < rng.random() for _ in range(200)]
    for m in masks:
        h, w = m.shape
        encoded = coco_mask.frPyObjects(rle(m), h, w)
        assert np.array_equal(coco_mask.decode(encoded).astype(bool), m)
        assert coco_mask.area(encoded) == m.sum()
        if m.any():
            assert coco_mask.toBbox(encoded).tolist() == bbox(m)
    assert bbox(np.zeros((2, 2), bool)) is None


def check_coco_file(root, scene_dir) -> int:
    """pycocotools reads the file; every annotation decodes to its instance's mask_visib/ exactly, its box is the
    amodal mask's, ignore marks visib_fract < 0.1, file names resolve. Returns the number of annotations."""
    coco = COCO(str(scene_dir / COCO_FILE))
    scene = bop.read_scene(scene_dir)
    seen = [i for i in bop.scene_instances(root, scene) if bop.read_instance_mask(i, "mask_visib").any()]
    assert sorted(coco.getImgIds()) == sorted(scene.gt)
    for img in coco.loadImgs(coco.getImgIds()):
        assert (scene_dir / img["file_name"]).is_file()
    anns = coco.loadAnns(sorted(coco.getAnnIds()))
    assert len(anns) == len(seen)            # in instance order, those without a visible pixel left out
    for a, inst in zip(anns, seen):
        assert (a["image_id"], a["category_id"]) == (inst.im_id, inst.obj_id)
        assert np.array_equal(coco.annToMask(a).astype(bool), bop.read_instance_mask(inst, "mask_visib"))
        amodal = "mask" if inst.path("mask").is_file() else "mask_matte"
        assert a["bbox"] == bbox(bop.read_instance_mask(inst, amodal))
        assert a["ignore"] == (inst.visib_fract < 0.1) and a["iscrowd"] == 0
    assert {c["id"] for c in coco.loadCats(coco.getCatIds())} == set(bop.read_models_info(root))
    return len(anns)


def test_annotate_writes_coco_beside_a_dataset_but_never_over_its_own(tmp_path):
    """On someone's BOP dataset: written where mask_visib/ is there, left alone where the dataset has its own
    scene_gt_coco.json (the BOP toolkit's), rewritten when it is ours."""
    root = write_fixture(tmp_path / "ds", n_images=4)
    scene_dir = root / "train_pbr" / "000000"
    assert write_split_coco(root, "train_pbr", own_only=True) == 1
    assert check_coco_file(root, scene_dir) > 0
    theirs = {"info": {"contributor": "bop_toolkit"}, "images": [], "annotations": [], "categories": []}
    (scene_dir / COCO_FILE).write_text(json.dumps(theirs))
    assert write_split_coco(root, "train_pbr", own_only=True) == 0
    assert json.loads((scene_dir / COCO_FILE).read_text()) == theirs
    bare = shutil.copytree(root, tmp_path / "bare")
    shutil.rmtree(bare / "train_pbr" / "000000" / "mask_visib")
    (bare / "train_pbr" / "000000" / COCO_FILE).unlink()
    assert write_split_coco(bare, "train_pbr", own_only=True) == 0      # no visible masks: nothing to segment
