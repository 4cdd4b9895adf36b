"""annotate's records and what is rebuilt from them: the per-image records `SCENE/.annotate/IMID.json`, each
scene's scene_rfa.json, the report (annotate_report.json) and its summary table, the silhouette IoU against the
dataset's own mask/."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .. import bop
from ..errors import InputError

RECORDS = ".annotate"                      # per-image records, inside each scene folder


WORST = 10                                 # instances listed in the summary


def read_record(path: Path) -> dict | None:
    if not path.is_file():
        return None
    try:   # records are written atomically: an unreadable one is damage, not a killed run
        rec = json.loads(path.read_text())
        rec["instances"] = {int(e["gt_index"]): e for e in rec["instances"]}
        return rec
    except (json.JSONDecodeError, KeyError, TypeError, ValueError):
        raise InputError(path, "damaged annotation record; delete it and rerun with --resume") from None


def mask_agreement(inst: bop.Instance, silhouette: np.ndarray) -> dict:
    """IoU of the matte's silhouette with the dataset's amodal mask/ (None without one)."""
    p = inst.path("mask")
    if not p.is_file():
        return {"mask_px": None, "iou": None}
    mask = bop.read_instance_mask(inst)   # of the image's size, or one InputError
    union = int((mask | silhouette).sum())
    return {"mask_px": int(mask.sum()), "iou": float((mask & silhouette).sum() / union) if union else None}


def scene_records(scene_dir: Path) -> dict[int, dict]:
    recs = {}
    for p in sorted((Path(scene_dir) / RECORDS).glob("[0-9]*.json")):
        r = read_record(p)
        recs[int(r["im_id"])] = r
    return recs


def write_scene_rfa(scene: bop.Scene, recs: dict[int, dict]) -> None:
    """scene_rfa.json of one scene: every image of scene_gt.json, an entry per instance ({} where none)."""
    entries = {im: [{} for _ in gts] for im, gts in scene.gt.items()}
    for im, r in recs.items():
        for k, e in r["instances"].items():
            if im in entries and k < len(entries[im]):
                entries[im][k] = e["scene_rfa"]
    for p in scene.dir.glob(".scene_rfa.*.json"):   # a killed rebuild's temporary (we hold the lock)
        p.unlink(missing_ok=True)
    bop.write_scene_json(scene.dir, "scene_rfa", entries)


def rebuild(root, split: str, report: Path) -> list[dict]:
    """scene_rfa.json of every scene of `split` with records, and the report of every annotated split, from the
    records; returns the report's rows."""
    from ..io import write_json
    from .coco import write_split_coco
    from .work import scene_json_lock

    with scene_json_lock(root):
        for scene in bop.read_split(root, split).values():
            recs = scene_records(scene.dir)
            if recs:
                write_scene_rfa(scene, recs)
        write_split_coco(root, split, own_only=True)   # where the dataset has mask_visib/ and no COCO file of its own
        rows = [e["report"] for sp in bop.splits(root) for d in bop.scene_dirs(Path(root) / sp)
                for r in scene_records(d).values() for e in r["instances"].values()]
        write_json(report, {"dataset": str(Path(root).resolve()), "summary": summarize(rows), "instances": rows})
    return rows


def summarize(rows: list[dict], worst: int = WORST) -> dict:
    """IoU distribution over the instances that have a dataset mask; the worst of them."""
    ious = np.array([r["iou"] for r in rows if r.get("iou") is not None], np.float64)
    stats = {"iou_median": float(np.median(ious)), "iou_p5": float(np.percentile(ious, 5)),
             "iou_min": float(ious.min())} if len(ious) else {"iou_median": None, "iou_p5": None, "iou_min": None}
    ranked = sorted((r for r in rows if r.get("iou") is not None), key=lambda r: r["iou"])
    secs = [r["seconds"] for r in rows if r.get("seconds") is not None]
    return {"instances": len(rows), "with_mask": len(ious), **stats,
            "seconds_per_instance": float(np.mean(secs)) if secs else None,
            "worst": [{k: r[k] for k in ("instance", "obj_id", "iou", "matte_px", "mask_px", "valid_px")}
                      for r in ranked[:worst]]}


def summary_table(s: dict) -> str:
    if not s["with_mask"]:
        return f"{s['instances']} instances; no mask/ to compare the matte's silhouette with"
    lines = [f"IoU of the matte's silhouette with mask/ (amodal), {s['with_mask']} of {s['instances']} instances: "
             f"median {s['iou_median']:.4f}, p5 {s['iou_p5']:.4f}, min {s['iou_min']:.4f}",
             f"worst {len(s['worst'])}:", f"  {'instance':<32} {'obj':>4} {'IoU':>7} {'matte px':>9} "
             f"{'mask px':>8} {'valid px':>9}"]
    lines += [f"  {w['instance']:<32} {w['obj_id']:>4} {w['iou']:>7.4f} {w['matte_px']:>9} {w['mask_px']:>8} "
              f"{w['valid_px']:>9}" for w in s["worst"]]
    return "\n".join(lines)
