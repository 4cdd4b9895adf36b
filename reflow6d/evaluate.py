"""`reflow6d evaluate`'s work: a trained checkpoint's estimates on a dataset split (reflow6d.boxes chooses the
boxes) or a pack's test crops (reflow6d.pack), scored by reflow6d.scoring and written by reflow6d.report. No click
here (reflow6d.commands holds the command): the learner machine imports this module.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from matting_render import bop
from matting_render.errors import InputError
from matting_render.io import all_or_nothing, read_image

from . import metrics as M
from .boxes import check_box_noise, load_detections, target_boxes
from .report import write_overlays, write_reports
from .scoring import ImageView, ScoringModel, evaluate_estimates, gt_valid, load_targets, score_estimates


# ------------------------------------------------------------------------------------------------- inference
def run_predictor(predictor, scenes, jobs: dict, progress=True) -> list[dict]:
    """Pose estimates for the boxes `jobs` ({(scene_id, im_id): [(obj_id, box, detection score or None)]}, as
    target_boxes gives them); an estimate's score is its detection's, else the predictor's."""
    from matting_render.progress import bar

    estimates = []
    for (scene_id, im_id), im_jobs in bar(sorted(jobs.items()), progress, desc="predict", unit="img"):
        sc = scenes[scene_id]
        rgb = read_image(bop.image_path(sc.dir, "rgb", im_id))
        t0 = time.perf_counter()
        outs = predictor.predict(rgb, sc.K(im_id), [tuple(j[1]) for j in im_jobs], [j[0] for j in im_jobs])
        elapsed = time.perf_counter() - t0
        for (obj_id, _, det_score), o in zip(im_jobs, outs):
            estimates.append({"scene_id": scene_id, "im_id": im_id, "obj_id": obj_id,
                              "score": float(det_score if det_score is not None else o.get("score", 1.0)),
                              "R": np.asarray(o["R"], np.float64).reshape(3, 3),
                              "t": np.asarray(o["t"], np.float64).reshape(3), "time": elapsed})
    return estimates


def evaluate_checkpoint(data, split, checkpoint, out, detections=None, method="reflow6d", device="cpu",
                        targets_filename=bop.TARGETS_FILE, vsd=True, n_overlays=20, progress=True,
                        box_noise: float = 0.0, box_seed: int = 0, runtime: str = "auto") -> tuple[dict, dict]:
    """Predict with a checkpoint (or a list of them, one per object: `reflow6d train --per-object`) on a split,
    score it, and write metrics.json, metrics.md, the BOP results CSV and overlays under `out`. Boxes:
    `detections` (a BOP detections JSON), else the GT visible boxes jittered by `box_noise` with `box_seed`
    (target_boxes; 0: as they are); metrics.json's "boxes" says which. The checkpoints' objects are checked
    against the dataset's models_info.json and objects.yaml first (Predictor.check_objects). Returns (metrics,
    {"metrics_json", "metrics_md", "csv", "overlays": [...]})."""
    from .bop_results import results_filename, write_results

    data, out = Path(data), Path(out)
    checkpoints = _checkpoint_files(checkpoint)
    check_box_noise(detections, [box_noise])
    names = bop.object_names(data)        # read first: a bad objects.yaml fails before the predictions
    infos = bop.read_models_info(data)
    scenes = bop.read_split(data, split)
    targets, _ = load_targets(data, split, scenes, targets_filename)
    dets = load_detections(detections) if detections else None
    predictors = _predictors(checkpoints, device, infos, names, bop.models_info_path(data),
                             bop.objects_yaml_path(data), runtime)
    jobs, boxes = target_boxes(data, scenes, targets, {int(o) for p in predictors for o in p.obj_ids}, dets,
                               box_noise, box_seed)
    estimates = _per_predictor(predictors, jobs, lambda p, mine: run_predictor(p, scenes, mine, progress))
    if detections:
        boxes.update(file=str(detections), description=f"detections {detections}")
    result = evaluate_estimates(data, split, estimates, targets_filename, vsd=vsd, progress=progress)
    result["method"], result["boxes"] = method, boxes
    result["checkpoint"] = str(checkpoints[0]) if len(checkpoints) == 1 else [str(c) for c in checkpoints]
    with all_or_nothing(out):     # scored first, then written: a refusal leaves no CSV or overlay behind
        csv = write_results(out / results_filename(method, data.name, split), estimates)
        overlays = write_overlays(data, split, scenes, estimates, infos, out / "overlays", n_overlays)
        mj, md = write_reports(result, out, names)
    return result, {"metrics_json": mj, "metrics_md": md, "csv": csv, "overlays": overlays}


class PackTest:
    """A pack's test crops ready to score (GT visible boxes): its images, the ScoringModel of each target object, and
    the targets, all of them or the first `n_targets` (a fixed subset: validation during training)."""

    def __init__(self, pack, n_targets: int | None = None):
        from .metrics import symmetry_transformations

        test = pack.meta["test"]
        if not test.get("n"):
            raise InputError(pack.path, "holds no test crops (packed with --test-split '')")
        self.pack, self.test = pack, test
        self.targets = test["targets"][:n_targets] if n_targets else test["targets"]
        self.images = {(im["scene_id"], im["im_id"]): (k, im) for k, im in enumerate(test["images"])}
        self.models = {}
        for o in sorted({t["obj_id"] for t in self.targets}):
            info = pack.models_info[o]
            self.models[o] = ScoringModel(info, pack.mesh(o), symmetry_transformations(pack.object_model(o),
                                                                                  M.MAX_SYM_DISC_STEP),
                                    M.model_keypoints(info))
        self._wanted = {(t["scene_id"], t["im_id"]) for t in self.targets}

    def estimates(self, predictors, progress=True) -> list[dict]:
        jobs = {k: v for k, v in pack_jobs(self.pack, predictors).items() if k in self._wanted}
        return _per_predictor(predictors, jobs, lambda p, mine: _run_on_windows(p, mine, self.images, progress))

    def score(self, estimates, vsd=True, progress=True) -> dict:
        pack, test = self.pack, self.test

        def view(scene_id, im_id, im_targets, want_depth):
            from .pack import test_depth

            k, im = self.images[(scene_id, im_id)]
            valid = gt_valid(im["gts"], im["gt_info"], im_targets, visib_gt_min=-1.0)
            return ImageView(scene_id, im_id, im["gts"], np.asarray(im["K"], np.float64).reshape(3, 3), valid,
                              im["width"], test_depth(pack, k) if want_depth else None)

        head = {"dataset": pack.meta["dataset"], "split": test["split"], "targets": test["targets_source"],
                "image_width": test["image_width"]}
        return score_estimates(head, self.targets, view, self.models, estimates, vsd, progress=progress)


def evaluate_pack(pack_path, checkpoint, out, method="reflow6d", device="cpu", vsd=True, progress=True,
                  runtime="auto") -> tuple[dict, dict]:
    """evaluate_checkpoint on a pack's test crops (reflow6d.pack: the GT visible boxes; no overlays, the pack holds
    no whole images). The same scores as from the folder, up to the crops (docs/MODEL.md, the pack)."""
    from .bop_results import results_filename, write_results
    from .pack import read_pack

    pack, out = read_pack(pack_path), Path(out)
    test = PackTest(pack)
    predictors = _predictors(_checkpoint_files(checkpoint), device, pack.models_info, pack.names, pack.path,
                             pack.path, runtime)
    estimates = test.estimates(predictors, progress)
    result = test.score(estimates, vsd, progress)
    result.update(method=method, boxes=test.test["boxes"], pack=str(pack.path))
    files = [str(c) for c in _checkpoint_files(checkpoint)]
    result["checkpoint"] = files[0] if len(files) == 1 else files
    with all_or_nothing(out):
        csv = write_results(out / results_filename(method, pack.meta["dataset"], test.test["split"]), estimates)
        mj, md = write_reports(result, out, pack.names)
    return result, {"metrics_json": mj, "metrics_md": md, "csv": csv, "overlays": []}


def pack_jobs(pack, predictors) -> dict:
    """{(scene_id, im_id): [(obj_id, box, (window, CropRecord))]} of the pack's test crops; the predictors must
    crop as the pack did (its input_res and pad_scale)."""
    from .pack import decode_rgb, piece, row_record

    made = pack.meta["config"]["data"]
    for p in predictors:
        if (p.cfg.data.input_res, p.cfg.data.pad_scale) != (made["input_res"], made["pad_scale"]):
            raise InputError(p.path, f"crops at input_res {p.cfg.data.input_res}, pad_scale {p.cfg.data.pad_scale}; "
                                     f"the pack {pack.path} holds crops at {made['input_res']}, {made['pad_scale']}")
    jobs: dict = {}
    rows, ids = pack["test_records"], pack["test_jobs"]
    for j in range(len(rows)):
        rec = row_record(rows[j])[0]
        window = decode_rgb(piece(pack["test_rgb"], pack["test_rgb_ends"], j))
        jobs.setdefault((int(ids[j, 0]), int(ids[j, 1])), []).append((rec.obj_id, rec.bbox, (window, rec)))
    return jobs


def _run_on_windows(predictor, jobs: dict, images: dict, progress=True) -> list[dict]:
    """run_predictor on a pack's windows: each box cropped from its window (timed, as predict times its crops)."""
    from matting_render.progress import bar

    from .data import crop_for_inference
    from .model import input_normalisation

    cfg = predictor.cfg.data
    norm = input_normalisation(predictor.cfg.model)
    estimates = []
    for (scene_id, im_id), im_jobs in bar(sorted(jobs.items()), progress, desc="predict", unit="img"):
        im = images[(scene_id, im_id)][1]
        K = np.asarray(im["K"], np.float64).reshape(3, 3)
        t0 = time.perf_counter()
        crops = [crop_for_inference(win, rec.bbox, cfg.input_res, cfg.pad_scale, norm,
                                    window=(rec.image_wh, rec.frame_scale, rec.frame_offset))
                 for _, _, (win, rec) in im_jobs]
        outs = predictor.predict_crops(crops, K, im_jobs[0][2][1].image_wh, [j[0] for j in im_jobs], t0)
        elapsed = time.perf_counter() - t0
        for (obj_id, _, _), o in zip(im_jobs, outs):
            estimates.append({"scene_id": scene_id, "im_id": im_id, "obj_id": obj_id, "score": float(o["score"]),
                              "R": np.asarray(o["R"], np.float64).reshape(3, 3),
                              "t": np.asarray(o["t"], np.float64).reshape(3), "time": elapsed})
    return estimates


def _checkpoint_files(checkpoint) -> list[Path]:
    checkpoints = [Path(c) for c in (checkpoint if isinstance(checkpoint, (list, tuple)) else [checkpoint])]
    for c in checkpoints:
        if not c.is_file():
            raise InputError(c, "checkpoint not found")
    return checkpoints


def _per_predictor(predictors, jobs: dict, run) -> list[dict]:
    """Each predictor run (`run(predictor, its jobs)`) on the jobs of its own objects; the estimates with their
    image's whole time."""
    runs = []
    for p in predictors:
        own = {int(o) for o in p.obj_ids}
        mine = {k: [j for j in v if j[0] in own] for k, v in jobs.items()}
        runs.append(run(p, {k: v for k, v in mine.items() if v}))
    return _same_time_per_image(runs)


def _same_time_per_image(runs: list[list[dict]]) -> list[dict]:
    """The estimates of every predictor's run, each carrying its image's whole time (BOP: the same on every row
    of an image): with one checkpoint per object, the sum of their times on that image."""
    total: dict = {}
    for estimates in runs:
        for key, t in {(e["scene_id"], e["im_id"]): e["time"] for e in estimates}.items():
            total[key] = total.get(key, 0.0) + t
    return [dict(e, time=total[(e["scene_id"], e["im_id"])]) for estimates in runs for e in estimates]


def _predictors(checkpoints, device, infos, names, infos_path, names_path, runtime="auto") -> list:
    """One Predictor per checkpoint, each checked against the dataset's objects (models_info entries `infos` read
    from `infos_path`, names from `names_path`); no object in two of them."""
    from .infer import Predictor

    predictors, seen = [], {}
    for c in checkpoints:
        p = Predictor.from_checkpoint(c, device=device, runtime=runtime)
        p.check_objects(infos, infos_path, names, names_path)
        for o in p.obj_ids:
            if int(o) in seen:
                raise InputError(c, f"object {o} is also in {seen[int(o)]}: give one checkpoint per object")
            seen[int(o)] = c
        predictors.append(p)
    return predictors
