"""`matting-render annotate`: refractive mattes for the GT poses of an existing BOP dataset (real RGB: TOD,
ClearPose converted to BOP, one's own captures), written beside its files in the layout of CONVENTIONS.md.

Per GT instance, exactly as `render` makes them: the Gray-code matte of the object alone at its GT pose with its
image's camera (`render.MatteView` -> `decode`) gives flow/ and rho/ and the matte's silhouette, kept in
mask_matte/ (mask/ stays the dataset's); Blender's position pass of the object alone (`render.SceneImage`, no
distractors) gives xyz/. scene_rfa.json gets the entry `render` writes. Nothing of the dataset is modified.

Work unit: one image (its selected instances). One Blender process renders the data passes of a chunk of units,
one its mattes; per unit the files are written with atomic writers, then its record `SCENE/.annotate/IMID.json`
(written last: the unit is done). A marker in `.annotate/pending/` names the instances being written, so a killed
run's partial files are known to be annotate's and --resume may replace them. scene_rfa.json and the report are
rebuilt from all records at the end of every run under `work.scene_json_lock`, so shards merge.
Screen: docs/ANNOTATE.md.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
import time
from pathlib import Path

import numpy as np

from .. import bop
from ..config import RenderConfig, SceneConfig
from ..errors import InputError
from ..maps import ANNOTATED
from ..matte.recipe import MatteRecipe
from ..render.devices import choose_device
from ..render.jobs import DEFAULT_WORKERS
from .annotate_records import RECORDS, mask_agreement, read_record, rebuild
from .models import check_watertight, closed_surface, open_edge_count

OUTPUTS = tuple(m.name for m in ANNOTATED)   # the maps annotate writes (maps.MAPS)
MODEL_DIRS = ("models", "models_eval")     # looked up in this order when --models-dir is not given
REPORT = "annotate_report.json"


@dataclasses.dataclass(frozen=True)
class Options:
    """What changes an annotation's files (a record keeps them; --resume refuses records made otherwise)."""

    screen_offset_mm: float = SceneConfig.screen_offset_mm   # screen this far behind the bounding sphere
    screen_depth_mm: float | None = None                     # or a fixed camera z for every instance
    ior: float | None = None                 # None: models/objects.yaml's per object, else RenderConfig.ior
    recipe: MatteRecipe = MatteRecipe()      # the matte settings, as a dataset config's `render:` keys
    crease_deg: float = RenderConfig.crease_deg   # shading normals (docs/RENDERING.md, "Shading normals")
    models_dir: str | None = None
    repair: bool = False

    def settings(self) -> dict:
        """The options flat (the recipe's keys in place of `recipe`), as a record keeps them."""
        d = {k2: v2 for k, v in dataclasses.asdict(self).items()
             for k2, v2 in (v.items() if k == "recipe" else [(k, v)])}
        d["models_dir"] = str(Path(self.models_dir).resolve()) if self.models_dir else None
        return d


# what annotate's `--set` may change: the dataset config keys it shares (docs/ANNOTATE.md)
SET_KEYS = {"render": tuple(f.name for f in dataclasses.fields(MatteRecipe)) + ("ior", "crease_deg"),
            "scene": ("screen_offset_mm", "screen_depth_mm")}


def options_with_overrides(opts: Options, overrides) -> Options:
    """`opts` with `--set KEY=VALUE` texts applied (render.* and scene.* keys of SET_KEYS, checked as a dataset
    config's); a bad one is one InputError naming it."""
    from ..config import parse_render_section
    from ..config_tree import parse_override
    from ..validation import number

    for text in overrides:
        label = f"--set {text}"
        key, value = parse_override(text, label)
        section, _, name = key.partition(".")
        if name not in SET_KEYS.get(section, ()):
            known = ", ".join(f"{s}.{k}" for s, keys in SET_KEYS.items() for k in keys)
            raise InputError(label, f"{key}: annotate takes {known}")
        if section == "render":
            current = {**dataclasses.asdict(opts.recipe), "crease_deg": opts.crease_deg}
            current.update({} if opts.ior is None else {"ior": opts.ior}, **{name: value})
            r = parse_render_section(label, current)
            if isinstance(r.ior, tuple):   # annotate keeps the dataset's poses: one IOR per object, not a draw
                raise InputError(label, f"{key}: annotate takes one IOR (a number), not a range")
            opts = dataclasses.replace(opts, recipe=r.matte, crease_deg=r.crease_deg,
                                       ior=r.ior if "ior" in current else None)
        else:
            v = None if value is None and name == "screen_depth_mm" else number(label, key, value, float, 0.0,
                                                                                 lo_open=True)
            opts = dataclasses.replace(opts, **{name: v})
    if opts.screen_depth_mm is not None and any(t.startswith("scene.screen_offset_mm") for t in overrides):
        raise InputError("--set", "give scene.screen_offset_mm or scene.screen_depth_mm, not both")
    return opts


@dataclasses.dataclass(frozen=True)
class Model:
    obj_id: int
    file: Path            # the model file found (dataset or --models-dir)
    render_path: Path     # what Blender loads: `file`, or its repaired copy in the scratch folder
    radius: float         # mm, farthest vertex from the model origin (the screen rule's bounding sphere)
    ior: float
    vertices: np.ndarray  # (N, 3) mm, to check poses before rendering
    repaired: object = None   # trimesh of the repaired copy (--repair), written to render_path before rendering
    repair: dict | None = None


@dataclasses.dataclass(frozen=True)
class Unit:
    """One image of the dataset with the instances to annotate and each one's screen depth (mm)."""

    instances: tuple
    screens: tuple

    @property
    def first(self) -> bop.Instance:
        return self.instances[0]

    @property
    def name(self) -> str:
        i = self.first
        return f"{i.split}/{i.scene_id:06d}/{i.im_id:06d}"

    @property
    def record(self) -> Path:
        return self.first.scene_dir / RECORDS / f"{self.first.im_id:06d}.json"

    @property
    def pending(self) -> Path:
        return self.first.scene_dir / RECORDS / "pending" / f"{self.first.im_id:06d}.json"

    def work(self, root) -> Path:
        i = self.first
        return Path(root) / ".work" / f"annotate_{i.split}_{i.scene_id:06d}_{i.im_id:06d}"


# ----------------------------------------------------------------------------------------------- models
def model_folders(root, models_dir) -> list[Path]:
    return [Path(models_dir)] if models_dir else [Path(root) / d for d in MODEL_DIRS]


def model_name(obj_id: int) -> str:
    return bop.model_path("", obj_id).name     # obj_000001.ply, in any models folder


def find_model(root, models_dir, obj_id: int) -> Path | None:
    return next((p for p in (f / model_name(obj_id) for f in model_folders(root, models_dir)) if p.is_file()), None)


def repair_mesh(mesh, path):
    """Close small holes (trimesh.repair.fill_holes) and orient the faces; (repaired mesh, what changed)."""
    import trimesh

    m = mesh.copy()
    before, n_faces = open_edge_count(m), len(m.faces)
    trimesh.repair.fill_holes(m)
    trimesh.repair.fix_normals(m)
    if not m.is_watertight:
        raise InputError(path, f"mesh is not watertight ({before} open edges) and --repair could not close it "
                               f"({open_edge_count(m)} open edges left): close the holes (e.g. Blender 3D-Print "
                               "toolbox, MeshLab) and retry")
    return m, {"open_edges": before, "faces_added": len(m.faces) - n_faces}


def load_model(root, obj_id: int, insts: list, opts: Options, iors: dict) -> Model:
    """One object's model, checked: found, readable, closed (or repaired with --repair)."""
    from .. import io
    from ..scenes.common import model_geom

    path = find_model(root, opts.models_dir, obj_id)
    if path is None:
        where = model_folders(root, opts.models_dir)
        first = next(i for i in insts if i.obj_id == obj_id)
        raise InputError(where[0] / model_name(obj_id),
                         f"no model for obj_id {obj_id} (posed in {first.json_path('scene_gt')} image "
                         f"{first.im_id} instance {first.gt_index}; looked in {', '.join(map(str, where))})")
    mesh = io.read_mesh(path)
    closed, repaired, repair = closed_surface(mesh), None, None
    if not closed.is_watertight:
        if not opts.repair:
            try:
                check_watertight(closed, path)
            except InputError as e:
                raise InputError(path, e.problem + ", or rerun with --repair") from None
        repaired, repair = repair_mesh(closed, path)
    ior = opts.ior if opts.ior is not None else iors.get(obj_id, RenderConfig.ior)
    return Model(obj_id, path, path, model_geom(mesh).radius, float(ior), np.asarray(mesh.vertices, np.float64),
                 repaired, repair)


def load_models(root, insts: list, opts: Options, scratch: Path) -> dict[int, Model]:
    """Every posed object's model; repaired ones will be rendered from a copy in `scratch` (never written over
    the dataset's file)."""
    iors = bop.object_iors(root) if opts.ior is None else {}
    models = {}
    for oid in sorted({i.obj_id for i in insts}):
        m = load_model(root, oid, insts, opts, iors)
        if m.repaired is not None:
            m = dataclasses.replace(m, render_path=scratch / m.file.name)
        models[oid] = m
    return models


def write_repaired(models: dict[int, Model]) -> None:
    from .. import io

    for m in models.values():
        if m.repaired is not None:
            with io.atomic_target(m.render_path) as tmp:
                m.repaired.export(tmp)


# ----------------------------------------------------------------------------------------------- plan
def screen_depth(inst: bop.Instance, model: Model, opts: Options) -> float:
    """Camera z (mm) of the instance's screen: its bounding sphere's far side + the offset (render's rule for an
    image of one object), or the fixed depth, which must lie behind every vertex of the posed model."""
    z = (model.vertices @ inst.R.T + inst.t)[:, 2]
    if z.min() <= 0:
        raise InputError(inst.json_path("scene_gt"), f"image {inst.im_id} instance {inst.gt_index}: the posed "
                                                     f"model reaches behind the camera (z = {z.min():.1f} mm); "
                                                     "leave it out with --obj or --min-visib")
    if opts.screen_depth_mm is None:
        return float(inst.t[2]) + model.radius + opts.screen_offset_mm
    if opts.screen_depth_mm <= z.max():
        raise InputError(inst.json_path("scene_gt"), f"image {inst.im_id} instance {inst.gt_index}: "
                                                     f"--screen-depth-mm {opts.screen_depth_mm:g} is not behind "
                                                     f"the object (it reaches z = {z.max():.1f} mm)")
    return float(opts.screen_depth_mm)


def check_camera(inst: bop.Instance) -> None:
    """Refuse a K that the Blender camera cannot reproduce (bcommon.setup_camera: no skew)."""
    skew = inst.K[0][1]
    if abs(skew) > 1e-9:
        raise InputError(inst.json_path("scene_camera"), f"image {inst.im_id}: skewed cam_K (K[0][1] = {skew:g}) "
                                                         "is not supported by the Blender camera")


def plan(insts: list, models: dict[int, Model], opts: Options, shard: tuple[int, int] = (0, 1)) -> list[Unit]:
    """Units (images, in the dataset's order) of the selected instances; shard (k, n) keeps every n-th from k."""
    groups: dict = {}
    for i in insts:
        if (i.split, i.scene_id, i.im_id) not in groups:
            check_camera(i)
        groups.setdefault((i.split, i.scene_id, i.im_id), []).append(i)
    units = [Unit(tuple(g), tuple(screen_depth(i, models[i.obj_id], opts) for i in g)) for g in groups.values()]
    k, n = shard
    return units[k::n]


def done_indices(unit: Unit) -> set[int]:
    """gt indices of the unit whose record entry and files are all there."""
    rec = read_record(unit.record) or {"instances": {}}
    return {i.gt_index for i in unit.instances if i.gt_index in rec["instances"] and has_outputs(i, i.gt_index)}


def check_unit(unit: Unit, opts: Options, resume: bool) -> Unit | None:
    """The unit's instances still to annotate (None: all done); refuses existing files that annotate may not
    replace (any, without --resume; the dataset's own, with it) and an image annotated with other settings."""
    rec = read_record(unit.record)
    live = {k for k in rec["instances"] if has_outputs(unit.first, k)} if rec else set()
    now = opts.settings()   # a key a record lacks (an option added since) counts as its default, as that run used
    was = dict(Options().settings(), **(rec.get("settings") or {})) if rec else {}
    changed = [k for k in now if was.get(k) != now[k]]
    if live and changed:   # the image's finished instances were made otherwise
        diff = ", ".join(f"{k} {was.get(k)!r} there, {now[k]!r} now" for k in changed)
        raise InputError(unit.record, f"annotated with other settings ({diff}); rerun with those, or delete "
                                      "this split's annotations to start over")
    ours = (set(rec["instances"]) if rec else set()) | set(read_pending(unit))
    done = done_indices(unit) if resume else set()
    for inst in unit.instances:
        for kind in OUTPUTS:
            p = inst.path(kind)
            if p.exists() and not resume:
                raise InputError(p, "exists; annotate never overwrites a file (--resume keeps finished "
                                    "instances and completes the others)")
            if p.exists() and inst.gt_index not in ours:
                raise InputError(p, "exists and is not annotate's; annotate never overwrites the dataset's files")
    todo = [(i, s) for i, s in zip(unit.instances, unit.screens) if i.gt_index not in done]
    return Unit(tuple(i for i, _ in todo), tuple(s for _, s in todo)) if todo else None


def read_pending(unit: Unit) -> list[int]:
    if not unit.pending.is_file():
        return []
    try:
        return [int(k) for k in json.loads(unit.pending.read_text())["gt_index"]]
    except (json.JSONDecodeError, KeyError, TypeError, ValueError):
        raise InputError(unit.pending, "damaged marker; delete it (and that image's annotation files)") from None


def check_scene_rfa(units: list[Unit]) -> None:
    """A scene_rfa.json without annotation records is the dataset's own: annotate would have to replace it."""
    for d in sorted({u.first.scene_dir for u in units}):
        p = bop.scene_json_path(d, "scene_rfa")
        if p.is_file() and not any((d / RECORDS).glob("[0-9]*.json")):
            raise InputError(p, "exists and is not annotate's; annotate never overwrites the dataset's files")


def drop_temporaries(unit: Unit) -> None:
    """Hidden temporaries of atomic writes a killed run left for this unit's files (no other file matches)."""
    folders = [(i.path(k).parent, f".{i.stem}.", i.path(k).suffix) for i in unit.instances for k in OUTPUTS]
    folders += [(unit.record.parent, f".{unit.record.stem}.", ".json"),
                (unit.pending.parent, f".{unit.pending.stem}.", ".json")]
    for folder, prefix, suffix in folders:
        for p in folder.glob(f"{prefix}*{suffix}") if folder.is_dir() else []:
            p.unlink(missing_ok=True)


# ----------------------------------------------------------------------------------------------- rendering
class Annotator:
    """Renders and writes chunks of units of one dataset; thread-safe (all state per call)."""

    def __init__(self, root, models: dict[int, Model], opts: Options, threads: int, device: str = "cpu"):
        self.root, self.models, self.opts, self.threads, self.device = Path(root), models, opts, threads, device

    def jobs(self, unit: Unit, work: Path):
        """The unit's SceneImage (data passes of its objects; the 1-sample RGB is not used) and one MatteView per
        instance."""
        from ..io import write_png
        from ..render.jobs import MatteView, SceneImage, SceneObject

        first, opts = unit.first, self.opts
        w, h, K = first.width, first.height, first.K.tolist()
        write_png(work / "background.png", np.full((h, w, 3), 128, np.uint8))
        objects = [SceneObject(str(self.models[i.obj_id].render_path), i.R.tolist(), i.t.tolist(),
                               self.models[i.obj_id].ior, crease_deg=opts.crease_deg) for i in unit.instances]
        image = SceneImage(out_dir=str(work / "scene"), K=K, width=w, height=h, screen_depth=max(unit.screens),
                           background=str(work / "background.png"), world_color=[0.0, 0.0, 0.0],
                           world_strength=0.0, rgb_samples=1, denoise=False, objects=objects,
                           margin=opts.recipe.code_margin)
        views = [MatteView(mesh_path=o.mesh_path, R=o.R, t=o.t, K=K, width=w, height=h,
                           out_dir=str(work / f"matte_{k}"), screen_depth=s, ior=o.ior, recipe=opts.recipe,
                           crease_deg=opts.crease_deg)
                 for k, (o, s) in enumerate(zip(objects, unit.screens))]
        return image, views

    def render_chunk(self, units: list[Unit]) -> list[dict]:
        from ..render.jobs import render_chunk

        t0 = time.perf_counter()
        images, views = [], []
        for u in units:
            work = u.work(self.root)
            shutil.rmtree(work, ignore_errors=True)
            work.mkdir(parents=True)
            image, unit_views = self.jobs(u, work)
            images.append(image)
            views += unit_views
        jobs = units[0].work(self.root) / "jobs"   # removed with the first unit's work folder
        res = render_chunk(images, views, threads=self.threads, work_dir=jobs, device=self.device)
        per = (time.perf_counter() - t0) / sum(len(u.instances) for u in units)
        return [self.write_unit(u, res.get("blender", ""), per) for u in units]

    def write_unit(self, unit: Unit, blender: str, seconds: float) -> dict:
        """The unit's files, then its record (merged with earlier instances of the image); on failure the unit's
        files are removed again."""
        from ..io import write_json

        work = unit.work(self.root)
        rec = read_record(unit.record) or {"instances": {}}
        kept = {k: e for k, e in rec["instances"].items()   # earlier runs' instances of the image, still there
                if k not in {i.gt_index for i in unit.instances} and has_outputs(unit.first, k)}
        write_json(unit.pending, {"gt_index": [i.gt_index for i in unit.instances]}, indent=None)
        try:
            raw = dict(np.load(work / "scene" / "raw.npz"))
            for k, inst in enumerate(unit.instances):
                kept[inst.gt_index] = self.write_instance(inst, k, raw, work / f"matte_{k}", unit.screens[k],
                                                          blender, seconds)
            record = {"im_id": unit.first.im_id, "settings": self.opts.settings(),
                      "instances": [kept[k] for k in sorted(kept)]}
            write_json(unit.record, record, indent=None)   # last: marks the unit done
        except BaseException:
            for inst in unit.instances:
                for kind in OUTPUTS:
                    inst.path(kind).unlink(missing_ok=True)
            raise
        finally:
            unit.pending.unlink(missing_ok=True)
        shutil.rmtree(work, ignore_errors=True)
        return record

    def write_instance(self, inst: bop.Instance, k: int, raw: dict, frames: Path, screen: float, blender: str,
                       seconds: float) -> dict:
        """The maps annotate writes (maps.ANNOTATED: flow, rho, xyz, mask_matte) of one instance; its record entry
        (scene_rfa entry and report row)."""
        from .instance_files import Passes, rfa_entry, write_maps

        p = Passes(raw, k, inst.R, inst.t, frames)
        write_maps(ANNOTATED, lambda m: inst.path(m.name), p)
        matte, man = p.matte, p.manifest
        m = self.models[inst.obj_id]
        rfa = rfa_entry(inst.obj_id, screen, m.ior, man, matte, self.opts.recipe, blender,
                        crease_deg=self.opts.crease_deg, device=self.device)
        rfa["annotate"] = {"model": relative(m.file, self.root), "repair": m.repair,
                           "screen": (f"bounding sphere + {self.opts.screen_offset_mm:g} mm"
                                      if self.opts.screen_depth_mm is None else "fixed")}
        row = {"instance": inst.name, "split": inst.split, "scene_id": inst.scene_id, "im_id": inst.im_id,
               "gt_index": inst.gt_index, "obj_id": inst.obj_id, "screen_depth_mm": screen,
               "matte_px": int(matte.mask.sum()), "valid_px": rfa["valid_px"], "seconds": round(seconds, 3),
               **mask_agreement(inst, matte.mask)}
        return {"gt_index": inst.gt_index, "obj_id": inst.obj_id, "scene_rfa": rfa, "report": row}


def has_outputs(inst: bop.Instance, gt_index: int) -> bool:
    """Whether instance `gt_index` of `inst`'s image has all of annotate's files."""
    return all(bop.map_path(inst.scene_dir, k, inst.im_id, gt_index).is_file() for k in OUTPUTS)


def relative(path: Path, root: Path) -> str:
    """`path` relative to the dataset when inside it (a record stays valid when the dataset moves)."""
    try:
        return Path(path).resolve().relative_to(Path(root).resolve()).as_posix()
    except ValueError:
        return str(Path(path).resolve())


# ----------------------------------------------------------------------------------------------- JSONs, report


# ----------------------------------------------------------------------------------------------- the run
@dataclasses.dataclass
class Run:
    """One run's scratch, and the output folders it found missing (removed again when left empty)."""

    root: Path
    scratch: Path
    new_dirs: list = dataclasses.field(default_factory=list)

    def cleanup(self, units: list[Unit]) -> None:
        for u in units:
            shutil.rmtree(u.work(self.root), ignore_errors=True)
        shutil.rmtree(self.scratch, ignore_errors=True)
        dirs = set(self.new_dirs) | {u.pending.parent for u in units}
        for d in [self.root / ".work"] + sorted(dirs, key=lambda p: -len(p.parts)):   # children first
            with contextlib.suppress(OSError):
                d.rmdir()   # only when empty


def select(root, split: str, objs, min_visib) -> list[bop.Instance]:
    """The split's GT instances of `objs` (--obj values: ids, 'obj_000003' or names; empty: all) at `min_visib`."""
    insts = bop.instances(root, split, bop.resolve_obj_ids(root, objs) if objs else None, min_visib)
    if not insts:
        raise InputError(Path(root) / split, "no GT instances to annotate (check --obj and --min-visib)")
    return insts


def prepare(root: Path, split: str, opts: Options, obj_ids, min_visib, shard, resume) -> tuple:
    """Everything that can refuse the job, before the first write: (this shard's units, what is left to render
    of them, the Run, the models)."""
    insts = select(root, split, obj_ids, min_visib)
    run = Run(root, root / ".work" / f"annotate_repaired_{os.getpid()}")
    models = load_models(root, insts, opts, run.scratch)
    units = plan(insts, models, opts, shard)
    todo = [t for t in (check_unit(u, opts, resume) for u in units) if t is not None]
    check_scene_rfa(units)
    dirs = {i.path(k).parent for u in todo for i in u.instances for k in OUTPUTS}
    dirs |= {u.pending.parent for u in todo} | {u.record.parent for u in todo}
    run.new_dirs = [d for d in dirs if not d.exists()]
    return units, todo, run, models


def annotate_dataset(root, split: str, opts: Options = Options(), obj_ids=None, min_visib=None,
                     workers: int = DEFAULT_WORKERS,
                     shard: tuple[int, int] = (0, 1), resume: bool = False, chunk: int | None = None,
                     report=None, progress: bool = True, device: str = "auto") -> dict:
    """Annotate (the shard's part of) one split on `device` (devices.DEVICE_CHOICES); returns counts, timing and
    the report rows of its units."""
    from .work import chunked, run_chunks, worker_threads, writer_claim

    device = choose_device(device)     # before the first write: a GPU that is not there is one line, exit 2
    root = Path(root)
    report = Path(report) if report else root / REPORT
    units, todo, run, models = prepare(root, split, opts, obj_ids, min_visib, shard, resume)
    with writer_claim(root, sharded=shard[1] > 1):   # one annotate per dataset unless sharded; refused: no writes
        try:
            (root / ".work").mkdir(exist_ok=True)   # the first write: a read-only dataset stops here
            write_repaired(models)
            for u in todo:
                drop_temporaries(u)
            annotator = Annotator(root, models, opts, worker_threads(workers), device)
            seconds = run_chunks(annotator.render_chunk, chunked(todo, workers, chunk), workers,
                                 f"annotate {split}", "inst", progress,
                                 weight=lambda c: sum(len(u.instances) for u in c))
            rows = rebuild(root, split, report)
        except BaseException as e:
            run.cleanup(todo)
            if isinstance(e, OSError):    # read-only dataset, full disk: one line naming the file
                raise InputError(e.filename or root, e.strerror or str(e)) from None
            raise
    run.cleanup(todo)
    mine = {(i.split, i.scene_id, i.im_id, i.gt_index) for u in units for i in u.instances}
    rows = [r for r in rows if (r["split"], r["scene_id"], r["im_id"], r["gt_index"]) in mine]
    return {"rendered": sum(len(u.instances) for u in todo), "seconds": seconds, "rows": rows, "report": report,
            "repaired": {m.obj_id: m.repair for m in models.values() if m.repair}, "device": device}
