"""BOP dataset writer behind the `render` command: scenes -> Blender renders + mattes -> BOP folders and JSONs.

Work unit: one image of a split (`work.py`). Its scene comes from its kind's sampler (`scenes.kinds.KINDS`, seeded
by the split seed and im_id), so any process can render any image and get the same result (shards, workers and
resumed runs agree). Images are rendered in chunks (one Blender process for the RGB / data passes and the mattes of
a chunk), then written per image with atomic writers; the image's record `.parts/IMID.json` is written last and
marks it done. Scene JSONs (`scene_gt.json` ...) are rebuilt from all records at the end of every run, atomically
and under a file lock, so shards that share a folder merge, and a rerun with --resume renders only images without
a record.
"""
from __future__ import annotations

import dataclasses
import json
import shutil
import threading
import time
from pathlib import Path

import numpy as np

from .. import bop
from ..config import DatasetConfig
from ..errors import InputError
from ..maps import RENDERED
from ..render.devices import choose_device
from ..render.jobs import DEFAULT_WORKERS
from .coco import write_split_coco
from .instance_files import Passes, amodal_extent, gt_info, rfa_entry, write_maps
from .sensor import EFFECTS_STREAM, draw_effects
from .work import (
    SCENE_ID,
    FolderBusy,
    Task,
    chunked,
    clean_temp_files,
    part_path,
    plan,
    read_records,
    run_chunks,
    scene_dir,
    scene_json_lock,
    undo_failed_run,
    work_dir,
    worker_threads,
    writer_claim,
)

# -------------------------------------------------------------------------------------------- rendering
IOR_STREAM = 1729   # the per-instance IOR draws' stream (render.ior a range)


class Renderer:
    """Renders chunks of images of one dataset folder; thread-safe (all state per call)."""

    def __init__(self, cfg: DatasetConfig, out, models, threads: int = 0, device: str = "cpu"):
        from ..backgrounds import BackgroundSource

        self.cfg, self.out, self.threads, self.device = cfg, Path(out), threads, device
        self.stage_s: dict[str, float] = {}     # seconds per stage, summed over chunks (see `add_stage_s`)
        self._stage_lock = threading.Lock()
        self.models = {m.obj_id: m for m in models}
        self.backgrounds = BackgroundSource(cfg.render.backgrounds_dir if cfg.render.backgrounds == "dir" else None)

    def sample(self, tasks: list[Task], work: dict) -> dict:
        """The tasks' scenes {task: scenes.records.Scene} from the config's kind (scenes.kinds.KINDS), a split's
        images in one call (tabletop: a chunk's drops in one Blender process). `work`: {task: its scratch folder}."""
        from ..scenes.kinds import KINDS

        sampler = KINDS[self.cfg.scene.kind]
        models = {i: (self.mesh_path(i), m.mesh) for i, m in self.models.items()}
        scenes = {}
        for split in dict.fromkeys(t.split for t in tasks):
            group = [t for t in tasks if t.split == split]
            found = sampler(self.cfg, models, self.cfg.splits[split].seed,
                                     [(t.im_id, work[t]) for t in group], threads=self.threads)
            for t, s in zip(group, found, strict=True):
                self.draw_iors(s, self.cfg.splits[split].seed, t.im_id)
            scenes.update(zip(group, found, strict=True))
        return scenes

    def draw_iors(self, s, split_seed: int, im_id: int) -> None:
        """Each glass instance's IOR: its object's, or a draw from render.ior's [min, max] on a stream of its own
        (seeded by the split and the image, so the scene samplers' draws stay as they were)."""
        rng = np.random.default_rng([int(split_seed), int(im_id), IOR_STREAM])
        for inst in s.instances:
            ior = self.models[inst.obj_id].ior
            inst.ior = float(rng.uniform(*ior)) if isinstance(ior, tuple) else float(ior)

    def mesh_path(self, obj_id: int) -> str:
        return str(bop.model_path(self.out, obj_id))

    def jobs(self, s, work: Path):
        """The Blender jobs of one sampled scene: its SceneImage (background written to `work`) and one MatteView
        per instance."""
        from ..io import write_png
        from ..render.jobs import MatteView, SceneImage, SceneObject

        cfg, cam = self.cfg, self.cfg.camera
        if not s.keeps_rgb:   # the screen shows a background image behind the objects
            bg = self.backgrounds.srgb(cam.width, cam.height, np.random.default_rng(s.background_seed))
            write_png(work / "background.png", (bg * 255 + 0.5).astype(np.uint8))
        image = SceneImage(
            out_dir=str(work), K=cam.K, width=cam.width, height=cam.height, screen_depth=s.screen_depth,
            background=str(work / "background.png"), margin=cfg.render.matte.code_margin, world_color=s.world_color,
            world_strength=s.world_strength, lights=s.lights, distractors=s.distractors,
            objects=[SceneObject(mesh_path=self.mesh_path(i.obj_id), R=i.R, t=i.t, ior=i.ior,
                                  crease_deg=cfg.render.crease_deg)
                     for i in s.instances],
            rgb_samples=cfg.render.rgb_samples, denoise=cfg.render.denoise, seed=s.background_seed % 65536,
            denoise_quality=cfg.render.denoise_quality or "high", tabletop=s.tabletop)
        views = [MatteView(mesh_path=self.mesh_path(i.obj_id), R=i.R, t=i.t, K=cam.K, width=cam.width,
                           height=cam.height, out_dir=str(work / f"matte_{k}"), screen_depth=s.screen_depth,
                           ior=i.ior, recipe=cfg.render.matte,
                           crease_deg=cfg.render.crease_deg)
                 for k, i in enumerate(s.instances)]
        return image, views

    def render_chunk(self, tasks: list[Task]) -> list[dict]:
        from ..render.jobs import render_chunk

        work = {t: work_dir(self.out, t) for t in tasks}
        images, views = [], []
        for t in tasks:
            shutil.rmtree(work[t], ignore_errors=True)
            work[t].mkdir(parents=True)
        t0 = time.perf_counter()
        scenes = self.sample(tasks, work)
        self.add_stage_s({"scene sampling": time.perf_counter() - t0})
        for t in tasks:
            image, image_views = self.jobs(scenes[t], work[t])
            images.append(image)
            views += image_views
        # Job files inside the first image's work folder: removed with it, also after a killed run.
        jobs = work[tasks[0]] / "jobs"
        t0 = time.perf_counter()
        res = render_chunk(images, views, threads=self.threads, work_dir=jobs, device=self.device)
        per_image = [r.get("stage_s", {}) for r in res.get("images", [])]
        per_view = [r.get("stage_s", {}) for r in res.get("views", [])]
        # What the Blender process spent outside the images and views: start, imports, job and result files.
        self.add_stage_s({"blender start": time.perf_counter() - t0 - sum(
            r.get("seconds", 0.0) for r in res.get("images", []) + res.get("views", []))})
        self.add_stage_s(*({f"image {k}": v for k, v in d.items()} for d in per_image))
        self.add_stage_s(*({f"matte {k}": v for k, v in d.items()} for d in per_view))
        blender = res.get("blender", "")
        return [self.write_image(t, scenes[t], work[t], blender, res.get("gpu")) for t in tasks]

    def add_stage_s(self, *timings: dict) -> None:
        with self._stage_lock:
            for d in timings:
                for k, v in d.items():
                    self.stage_s[k] = self.stage_s.get(k, 0.0) + float(v)

    def write_image(self, task: Task, s, work: Path, blender: str, gpu: str | None = None) -> dict:
        """RGB, depth and every instance's files of one rendered image; its record (written last) marks it done."""
        from ..io import write_json

        t0 = time.perf_counter()
        d = scene_dir(self.out, task.split)
        raw = dict(np.load(work / "raw.npz"))
        seed = self.cfg.splits[task.split].seed
        fx = draw_effects(self.cfg.render, seed, task.im_id)     # the RGB's camera effects; the GT stays exact
        write_maps([m for m in RENDERED if not m.per_instance], lambda m: bop.map_path(d, m.name, task.im_id),
                   Passes(raw, effects=fx, effects_seed=[int(seed), int(task.im_id), EFFECTS_STREAM + 1]))
        gt, info, rfa = [], [], []
        for k, inst in enumerate(s.instances):
            entries = self.write_instance(d, task.im_id, k, inst, raw, work / f"matte_{k}", s, blender)
            for out, entry in zip((gt, info, rfa), entries):
                out.append(entry)
        cam = self.cfg.camera
        record = {"im_id": task.im_id, "scene_gt": gt, "scene_gt_info": info, "scene_rfa": rfa,
                  "scene_camera": {"cam_K": [float(x) for x in np.ravel(cam.K)], "depth_scale": bop.DEPTH_SCALE}}
        if fx.active:
            record["scene_camera"]["rgb_effects"] = fx.record()
        if gpu is not None:   # several GPUs: the one this image's Blender process had (jobs.worker_gpu)
            record["gpu"] = gpu
        write_json(part_path(self.out, task), record, indent=None)  # last: marks the image done
        shutil.rmtree(work, ignore_errors=True)
        self.add_stage_s({"BOP files": time.perf_counter() - t0})   # includes the decode, subtracted in stage_breakdown
        return record

    def write_instance(self, d: Path, im_id: int, k: int, inst, raw: dict, frames: Path, s, blender: str):
        """Masks, xyz and the decoded matte of instance k; returns its scene_gt, scene_gt_info, scene_rfa entries."""
        cfg, K = self.cfg, self.cfg.camera.K
        idx = raw["index"]
        p = Passes(raw, k, inst.R, inst.t, frames)
        mask, visib = p.amodal[0], idx == k + 1
        maps = [m for m in RENDERED if m.per_instance]
        write_maps([m for m in maps if m.source != "matte"], lambda m: bop.map_path(d, m.name, im_id, k), p)
        t0 = time.perf_counter()
        write_maps([m for m in maps if m.source == "matte"], lambda m: bop.map_path(d, m.name, im_id, k), p)
        matte, man = p.matte, p.manifest
        self.add_stage_s({"decode and matte files": time.perf_counter() - t0})
        m = self.models[inst.obj_id]
        gt = {"cam_R_m2c": [float(x) for x in np.ravel(inst.R)], "cam_t_m2c": [float(x) for x in inst.t],
              "obj_id": int(inst.obj_id)}
        info = gt_info(mask, visib, idx > 0, *amodal_extent(mask, K, inst.R, inst.t, m.mesh))
        rfa = rfa_entry(inst.obj_id, s.screen_depth, inst.ior, man, matte, cfg.render.matte, blender,
                        rgb_samples=cfg.render.rgb_samples, denoise=cfg.render.denoise,
                        denoise_quality=cfg.render.denoise_quality or "high", crease_deg=cfg.render.crease_deg,
                        device=self.device)
        if s.keeps_rgb:    # the RGB is not the matte over a screen image: the loader keeps it (bop.Instance)
            rfa["scene"] = s.kind
        return gt, info, rfa


# ----------------------------------------------------------------------------- per-instance files (render, annotate)


# -------------------------------------------------------------------------------------------- JSONs
def camera_json(cfg: DatasetConfig) -> dict:
    c = cfg.camera
    return bop.camera_json(c.width, c.height, c.fx, c.fy, c.cx, c.cy)


def write_scene_jsons(out, cfg: DatasetConfig) -> dict[str, int]:
    """Rebuild every split's scene JSONs and test_targets_bop19.json from the per-image records."""
    with scene_json_lock(out):
        return _write_scene_jsons(out, cfg)


def _write_scene_jsons(out, cfg: DatasetConfig) -> dict[str, int]:
    counts, targets = {}, []
    for split in cfg.splits:
        recs = read_records(out, split)
        counts[split] = len(recs)
        if not recs:
            continue
        bop.write_scene_jsons(scene_dir(out, split), recs)
        write_split_coco(out, split)   # from the masks just written: boxes and segmentations for detectors
        if split == "test":
            targets = bop.derive_targets(SCENE_ID, {i: r["scene_gt"] for i, r in recs.items()},
                                         {i: r["scene_gt_info"] for i, r in recs.items()})
    if "test" in cfg.splits:
        bop.write_targets(out, targets)
    return counts


def config_fingerprint(cfg: DatasetConfig) -> dict:
    d = cfg.to_dict()
    d.pop("path")
    for s in d["splits"].values():
        s.pop("views")  # more views may be added later
    return _drop_unset(json.loads(json.dumps(d)))  # tuples -> lists, as read back from disk


def _drop_unset(v):
    """Leave out keys whose value is null (unset options), so a key added later with a null default does not
    make earlier datasets look as if they came from another config."""
    if isinstance(v, dict):
        return {k: _drop_unset(x) for k, x in v.items() if x is not None}
    if isinstance(v, list):
        return [_drop_unset(x) for x in v]
    return v


# scene keys only tabletop scenes read, and what a tabletop fingerprint without a key meant (issue 29's room:
# before walls, floor and textures had these defaults, a dataset rendered then had none of them)
TABLETOP_ONLY = ("table_half_mm", "drop_area_mm", "roll_deg", "sky_strength", "sun_elevation_deg", "area_lights",
                 "walls", "floor", "textures", "table_textures_dir", "distractors_dir", "hdri_dir", "hdri_strength")
TABLETOP_BEFORE = {"walls": False, "floor": False, "textures": "plain"}


def _comparable(fingerprint: dict) -> dict:
    """A fingerprint without unset keys and without scene/render keys at their defaults: a key added later (whose
    default keeps the old behaviour) is missing from earlier datasets' fingerprints and must not refuse --resume.
    A default that changed still refuses: the old fingerprint holds the old value (or, missing, TABLETOP_BEFORE's).
    Screen scenes leave out the keys only tabletops read."""
    from ..config import RenderConfig, SceneConfig

    fp = _drop_unset(fingerprint)
    scene = fp.get("scene")
    if isinstance(scene, dict):
        if scene.get("kind", "screen") != "tabletop":   # keys a screen scene never reads
            fp["scene"] = scene = {k: v for k, v in scene.items() if k not in TABLETOP_ONLY}
        else:
            fp["scene"] = scene = {**TABLETOP_BEFORE, **scene}
    for name, defaults in (("scene", dataclasses.asdict(SceneConfig())), ("render", RenderConfig().to_dict())):
        default = _drop_unset(json.loads(json.dumps(defaults)))
        if isinstance(fp.get(name), dict):
            fp[name] = {k: v for k, v in fp[name].items() if k not in default or default[k] != v}
    return fp


def check_scenes_fit(cfg: DatasetConfig, models) -> None:
    """Sample the first image of every split before anything is written: constraints no scene can meet are a
    config error (InputError naming the config), not a failure halfway through a render."""
    from ..scenes.common import model_geom
    from ..scenes.screen import sample_scene

    geoms = {m.obj_id: model_geom(m.mesh) for m in models}
    for split in cfg.splits.values():   # the screen sampler for every kind: a tabletop's drops need Blender
        if split.views > 0:
            sample_scene(cfg, geoms, split.seed, 0)


def _check(cfg: DatasetConfig, out: Path) -> list:
    """Everything that can refuse the job, before the first write; returns the models. A folder that holds a
    dataset of another config is refused with or without --resume: adding to it would mix two configs."""
    from ..io import read_json
    from ..scenes.assets import check_assets
    from . import models as mdl

    fp_path = out / "render_config.json"
    if fp_path.is_file() and _comparable(read_json(fp_path)) != _comparable(config_fingerprint(cfg)):
        raise InputError(cfg.path, f"{out} holds a dataset rendered with another config (its render_config.json); "
                                   "give another --out, or delete that folder to start over")
    models = mdl.build_models(cfg)        # validates every mesh
    check_assets(cfg)                     # textures, environment maps, distractors, backgrounds: each opened
    check_scenes_fit(cfg, models)
    return models


def _start(cfg: DatasetConfig, out: Path, models, alone: bool) -> None:
    """The dataset-wide files (models, fingerprint, camera); a killed run's temporaries go."""
    from ..io import write_json
    from . import models as mdl

    mdl.write_models(cfg, out, models)
    write_json(out / "render_config.json", config_fingerprint(cfg))
    bop.write_camera(out, camera_json(cfg))
    clean_temp_files(out, cfg.splits, alone)


def render_dataset(cfg: DatasetConfig, out, workers: int = DEFAULT_WORKERS, shard: tuple[int, int] = (0, 1),
                   resume: bool = False, chunk: int | None = None, threads: int | None = None,
                   progress: bool = True, device: str = "auto") -> dict:
    """Render (the shard's part of) the dataset into `out` on `device` (devices.DEVICE_CHOICES). Returns counts,
    timing and the device. One writer per folder unless sharded (work.writer_claim)."""
    device = choose_device(device)     # before the first write: a GPU that is not there is one line, exit 2
    out = Path(out)
    was = "new" if not out.exists() else "empty" if out.is_dir() and not any(out.iterdir()) else "used"
    tasks = plan(cfg, shard)
    try:
        models = _check(cfg, out)
        out.mkdir(parents=True, exist_ok=True)
        with writer_claim(out, sharded=shard[1] > 1) as alone:
            _start(cfg, out, models, alone)
            for t in tasks:  # scratch of this shard's images left by a killed run (other shards' stay untouched)
                shutil.rmtree(work_dir(out, t), ignore_errors=True)
            if resume:
                tasks = [t for t in tasks if not part_path(out, t).is_file()]
            else:
                for t in tasks:
                    part_path(out, t).unlink(missing_ok=True)
            seconds, stage_s = _render_tasks(cfg, out, models, tasks, workers, chunk, threads, progress, device)
            counts = write_scene_jsons(out, cfg)
    except FolderBusy:
        raise                          # the other run's folder: nothing of ours is in it
    except BaseException as e:
        undo_failed_run(out, tasks, was)
        if isinstance(e, OSError):    # full disk, read-only folder: one line naming the file (or the dataset)
            raise InputError(e.filename or out, e.strerror or str(e)) from None
        raise
    work = out / ".work"
    if work.is_dir() and not any(work.iterdir()):
        work.rmdir()
    return {"rendered": len(tasks), "seconds": seconds, "images": counts, "stage_s": stage_s, "device": device}


def _render_tasks(cfg, out: Path, models, tasks: list[Task], workers: int, chunk: int | None,
                  threads: int | None, progress: bool, device: str) -> float:
    """Render `tasks` in chunks on `workers` threads (one Blender process each); returns the seconds taken."""
    renderer = Renderer(cfg, out, models, threads=worker_threads(workers, threads), device=device)
    seconds = run_chunks(renderer.render_chunk, chunked(tasks, workers, chunk), workers, f"render {cfg.name}",
                         "img", progress)
    return seconds, stage_breakdown(renderer.stage_s)


def stage_breakdown(stage_s: dict) -> dict[str, float]:
    """The renderer's summed stage seconds with the BOP writing net of the decode (which it contains)."""
    out = dict(stage_s)
    if "BOP files" in out:
        out["BOP files"] -= out.get("decode and matte files", 0.0)
    return out
