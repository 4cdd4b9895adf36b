"""The cross-check: every instance's matte against an independent Mitsuba 3 rebuild of its calibration scene.

Data flow, one instance at a time:
  `read_instance_scenes` (bop.instances + the scene_rfa.json screen, every input checked before any rendering)
  -> `mitsuba_matte` (mitsuba_render.trace_refraction: flow, valid, mask; render_rho: rho)
  -> `compare_instance` (metrics + error maps: bop.read_matte's matte against Mitsuba's; rho judged against its
  sample noise, `rho_noise_sigma` + `RhoSums`) -> `heatmap_image` -> `threshold_failures`; all instances pooled by
  `PooledCounts` -> `pooled_metrics`.
`crosscheck_dataset` runs it over a dataset and returns the report dict; `commands.crosscheck_cmd` is the
`matting-render crosscheck` command around it (arguments, table, JSON, exit code). Variant choice:
mitsuba_setup.py; the Mitsuba scenes and renders: mitsuba_render.py. See docs/CROSSCHECK.md.
"""
from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import bop
from ..errors import InputError
from ..matte.files import Matte
from ..render.normals import CREASE_DEG
from .mitsuba_render import render_rho, trace_refraction
from .mitsuba_setup import libllvm_in_use, select_variant

# rho is judged by its bias and by an MAE against the sample noise of both renders (docs/CROSSCHECK.md, "rho");
# max_rho_mae is an optional absolute cap on the MAE of all pixels (None: off).
DEFAULT_THRESHOLDS = {"max_median_epe": 0.25, "max_p95_epe": 1.0, "min_mask_iou": 0.99, "max_rho_bias": 0.005,
                      "rho_mae_margin": 0.25, "rho_mae_tolerance": 0.001, "max_rho_outliers": 0.1,
                      "max_rho_mae": None}
RHO_OUTLIER_Z = 6.0       # |delta rho| / sigma above this is no sample noise (p ~ 2e-9 for Gaussian noise)
BIAS_SIGMAS = 3.0         # the bias limit widens by this many of the bias' own noise std (tiny instances)


# ----------------------------------------------------------------------------------------------- dataset
@dataclass(frozen=True)
class InstanceScene:
    """One instance's calibration scene as the dataset describes it: the bop.Instance (pose, K, image size, matte
    files), its model file, and the screen of its scene_rfa.json entry."""

    inst: bop.Instance
    mesh_path: Path
    screen_depth_mm: float
    ior: float
    margin_px: float | None          # the Gray code's margin (code.margin); None: no limit on the screen
    rho_samples: int | None = None   # Cycles samples of the dataset's rho (renderer.rho_samples); None: unrecorded
    crease_deg: float = CREASE_DEG   # shading normals of its renders (renderer.crease_deg; default: unrecorded)


def instance_scene(dataset, inst: bop.Instance) -> InstanceScene:
    """The instance with its screen (screen_depth_mm, ior, code.margin) and the sample count of its rho
    (renderer.rho_samples) from its scene_rfa.json entry."""
    path = inst.json_path("scene_rfa")
    where = f"image {inst.im_id} instance {inst.gt_index}"
    if not inst.rfa:
        raise InputError(path, f"{where}: no entry (the cross-check needs its screen_depth_mm and ior)"
                         if path.is_file() else "file not found (the cross-check needs each instance's "
                         "screen_depth_mm and ior)")
    code = inst.rfa.get("code") or {}
    n = (inst.rfa.get("renderer") or {}).get("rho_samples")
    if n is not None and (not isinstance(n, int) or isinstance(n, bool) or n < 1):
        raise InputError(path, f"{where}: renderer.rho_samples must be a positive integer, got {n!r}")
    return InstanceScene(inst, bop.model_path(dataset, inst.obj_id),
                         float(bop.require(inst.rfa, "screen_depth_mm", path, where)),
                         float(bop.require(inst.rfa, "ior", path, where)),
                         float(code["margin"]) if "margin" in code else None, n,
                         float((inst.rfa.get("renderer") or {}).get("crease_deg", CREASE_DEG)))


def read_instance_scenes(dataset, split: str | None = None, views: int | None = None) -> list[InstanceScene]:
    """Every instance of one split (None: every split that has scene_rfa.json entries, alphabetical; when none
    has, every split), of the first `views` images of each split, in the order of scene_gt.json. Fails
    (InputError) on a missing or malformed input, or an instance without its scene_rfa.json entry, before
    anything is rendered."""
    insts = bop.instances(dataset, split, images=views)
    if split is None:
        insts = sorted(insts, key=lambda i: i.split)            # stable: scene_gt.json order within a split
        with_rfa = {i.split for i in insts if i.rfa}
        insts = [i for i in insts if i.split in with_rfa] or insts
    scenes = [instance_scene(dataset, inst) for inst in insts]
    if not scenes:
        raise InputError(dataset, "no instances to check")
    for s in scenes:
        for p in (s.mesh_path, s.inst.path("flow"), s.inst.path("rho"), s.inst.path("mask")):
            if not p.is_file():
                raise InputError(p, "file not found")
    return scenes


# ----------------------------------------------------------------------------------------------- Mitsuba's matte
def mitsuba_matte(scene: InstanceScene, ds: Matte, *, rho_spp: int, max_depth: int, tir_reflects: bool, seed: int,
                  variant: str) -> tuple[Matte, float, float]:
    """Mitsuba's matte of one instance, and the seconds its trace and its rho took.

    rho is rendered inside the union of both masks; with rho_spp <= 0 it is skipped and the dataset's rho (`ds`)
    stands in."""
    inst = scene.inst
    w, h = inst.width, inst.height
    t0 = time.perf_counter()
    flow, valid, mask = trace_refraction(scene.mesh_path, inst.R, inst.t, inst.K, w, h, scene.screen_depth_mm,
                                         scene.ior, max_depth=max_depth, margin_px=scene.margin_px,
                                         variant=variant, tir_reflects=tir_reflects, crease_deg=scene.crease_deg)
    t1 = time.perf_counter()
    if rho_spp > 0:
        rho = render_rho(scene.mesh_path, inst.R, inst.t, inst.K, w, h, scene.screen_depth_mm, scene.ior,
                         spp=rho_spp, pixels=ds.mask | mask, margin_px=scene.margin_px, seed=seed, variant=variant,
                         crease_deg=scene.crease_deg)
    else:
        rho = np.asarray(ds.rho, np.float32)
    t2 = time.perf_counter()
    return Matte(flow, valid, rho, mask), t1 - t0, t2 - t1


# ----------------------------------------------------------------------------------------------- rho statistics
def rho_noise_sigma(rho_ds, rho_mi, n_ds: int, n_mi: int) -> np.ndarray:
    """Per-pixel std of rho_ds - rho_mi if both were sample noise alone: s * sqrt(1/n_ds + 1/n_mi).

    Every sample of either renderer's rho is 0 or 1 (a Fresnel-sampled specular path of weight 1 reaches the white
    screen or not), so a pixel's rho is a mean of n Bernoulli draws with per-sample std s = sqrt(r (1 - r)); r is
    the pixel's rho, estimated by the two renders' sample-weighted mean. See docs/CROSSCHECK.md, "rho"."""
    a, b = np.asarray(rho_ds, np.float64), np.asarray(rho_mi, np.float64)
    r = np.clip((n_ds * a + n_mi * b) / (n_ds + n_mi), 0.0, 1.0)
    return np.sqrt(r * (1.0 - r) * (1.0 / n_ds + 1.0 / n_mi))


@dataclass
class RhoSums:
    """Sums over the compared pixels (both masks) of d = rho_dataset - rho_mitsuba and of its noise sigma
    (rho_noise_sigma); `metrics` turns them into the rho numbers. Summed instance by instance for the pooled ones."""

    n: int = 0
    abs_sum: float = 0.0          # |d|
    n_core: int = 0               # the bias is taken over the core pixels only (see `add`)
    signed_sum: float = 0.0       # d
    var_sum: float = 0.0          # sigma^2: the bias' own noise
    outliers: int = 0             # |d| > RHO_OUTLIER_Z sigma: a sub-pixel geometric difference, not noise
    abs_in: float = 0.0           # |d| and sigma over the others (inliers)
    sigma_in: float = 0.0

    def add(self, d: np.ndarray, sigma: np.ndarray, core: np.ndarray | None = None) -> None:
        """`core` (bias_core): pixels away from the silhouette and the rim of total internal reflection (they and
        their neighbours inside both masks, with valid flow). At those edges a pixel's rho is an average over a
        step, and each renderer weighs the step with its own pixel filter (Cycles' Gaussian, Mitsuba's box): a
        difference of +-0.01-0.03 of the filters, not of the optics, that would bias small instances."""
        out = np.abs(d) > RHO_OUTLIER_Z * sigma + 1e-4        # 1e-4: float round-off where sigma is 0
        core = np.ones(d.shape, bool) if core is None else core
        self.n += int(d.size)
        self.abs_sum += float(np.abs(d).sum())
        self.n_core += int(core.sum())
        self.signed_sum += float(d[core].sum())
        self.var_sum += float((sigma[core] ** 2).sum())
        self.outliers += int(out.sum())
        self.abs_in += float(np.abs(d[~out]).sum())
        self.sigma_in += float(sigma[~out].sum())

    def merge(self, other: RhoSums) -> None:
        for k, v in vars(other).items():
            setattr(self, k, getattr(self, k) + v)

    def metrics(self) -> dict:
        n, n_in, nc = self.n, self.n - self.outliers, self.n_core
        return {"rho_px": n,
                "rho_mae": self.abs_sum / n if n else None,
                "rho_bias_px": nc,
                "rho_bias": self.signed_sum / nc if nc else None,
                "rho_bias_sigma": float(np.sqrt(self.var_sum)) / nc if nc else None,
                "rho_mae_inliers": self.abs_in / n_in if n_in else None,
                # E|d| = sigma sqrt(2/pi) for Gaussian d
                "rho_mae_expected": float(np.sqrt(2.0 / np.pi)) * self.sigma_in / n_in if n_in else None,
                "rho_outlier_frac": self.outliers / n if n else None}


# ----------------------------------------------------------------------------------------------- comparison
def _epe_stats(e: np.ndarray) -> dict:
    """Statistics of the EPE of the compared pixels."""
    return {"compared_px": int(e.size),
            "epe_median": float(np.median(e)) if e.size else None,
            "epe_p95": float(np.percentile(e, 95)) if e.size else None,
            "epe_max": float(e.max()) if e.size else None,
            "frac_epe_lt_0.5": float((e < 0.5).mean()) if e.size else None,
            "frac_epe_lt_1": float((e < 1.0).mean()) if e.size else None}


def bias_core(both_mask: np.ndarray, valid_ds, valid_mi) -> np.ndarray:
    """Pixels that, with their 8 neighbours, lie in both masks with valid flow in both (RhoSums.add)."""
    import cv2

    good = both_mask & np.asarray(valid_ds, bool) & np.asarray(valid_mi, bool)
    return cv2.erode(good.astype(np.uint8), np.ones((3, 3), np.uint8), borderValue=0).astype(bool)


def compare_instance(flow_ds, valid_ds, mask_ds, rho_ds, flow_mi, valid_mi, mask_mi, rho_mi, *,
                     rho_samples: tuple[int, int]) -> tuple[dict, dict]:
    """Metrics of the dataset's matte against Mitsuba's, and the error maps behind them.

    Flow is compared where both masks and both valid flags are set; rho inside both masks, against the noise of
    (dataset, Mitsuba) `rho_samples` samples per pixel; validity agreement over the union of the masks (so
    datasets that mark the background valid or not compare alike).
    """
    mask_ds, mask_mi = np.asarray(mask_ds, bool), np.asarray(mask_mi, bool)
    both_mask, union = mask_ds & mask_mi, mask_ds | mask_mi
    both = both_mask & np.asarray(valid_ds, bool) & np.asarray(valid_mi, bool)
    epe_map = np.linalg.norm(np.asarray(flow_ds, np.float64) - flow_mi, axis=-1)
    rho_d = np.asarray(rho_ds, np.float64) - rho_mi
    rho = RhoSums()
    core = bias_core(both_mask, valid_ds, valid_mi)
    rho.add(rho_d[both_mask], rho_noise_sigma(rho_ds, rho_mi, *rho_samples)[both_mask], core[both_mask])
    m = {
        "mask_px_dataset": int(mask_ds.sum()), "mask_px_mitsuba": int(mask_mi.sum()),
        **_epe_stats(epe_map[both]),
        "mask_iou": float(both_mask.sum() / union.sum()) if union.any() else 1.0,
        "valid_agreement": float((np.asarray(valid_ds, bool) == np.asarray(valid_mi, bool))[union].mean())
        if union.any() else 1.0,
        **rho.metrics(),
    }
    maps = {"epe": np.where(both, epe_map, np.nan), "rho_err": np.where(both_mask, np.abs(rho_d), np.nan),
            "mask_ds": mask_ds, "mask_mi": mask_mi, "rho": rho}
    return m, maps


def pooled_metrics(per_instance: list[dict], epes: list[np.ndarray], inter: int, union: int,
                   valid_same: int, rho: RhoSums | None = None) -> dict:
    """Dataset-wide numbers: EPE statistics of all compared pixels pooled, IoU and the rho numbers over all pixels."""
    e = np.concatenate(epes) if epes else np.zeros(0)
    return {"instances": len(per_instance), **_epe_stats(e),
            "mask_iou": float(inter / union) if union else 1.0,
            "valid_agreement": float(valid_same / union) if union else 1.0,
            **(rho or RhoSums()).metrics()}


def _rho_failures(m: dict, th: dict) -> list[str]:
    """The bias and the noise-consistent MAE (docs/CROSSCHECK.md, "rho"); [] when rho was not measured."""
    fails = []
    bias, lim = m.get("rho_bias"), th.get("max_rho_bias")
    if bias is not None and lim is not None:
        lim_b = lim + BIAS_SIGMAS * m["rho_bias_sigma"]
        if abs(bias) > lim_b:
            fails.append(f"rho_bias {bias:+.4f} beyond +-{lim_b:.4f}")
    mae, exp = m.get("rho_mae_inliers"), m.get("rho_mae_expected")
    margin, tol = th.get("rho_mae_margin"), th.get("rho_mae_tolerance")
    if mae is not None and exp is not None and margin is not None:
        lim_m = exp * (1.0 + margin) + (tol or 0.0)
        if mae > lim_m:
            fails.append(f"rho_mae_inliers {mae:.4f} > {lim_m:.4f} (noise {exp:.4f})")
    return fails


def threshold_failures(m: dict, th: dict) -> list[str]:
    """Which thresholds the metrics `m` pass; a metric that could not be computed on a visible object fails."""
    fails = []
    visible = m.get("mask_px_dataset", 1) + m.get("mask_px_mitsuba", 1) > 0
    checks = [("epe_median", "max_median_epe", False), ("epe_p95", "max_p95_epe", False),
              ("mask_iou", "min_mask_iou", True), ("rho_outlier_frac", "max_rho_outliers", False),
              ("rho_mae", "max_rho_mae", False), ("rho_bias", "max_rho_bias", None)]
    for key, tkey, is_min in checks:
        val, lim = m.get(key), th.get(tkey)
        if lim is None:
            continue
        if val is None:
            if visible:
                fails.append(f"{key} n/a")
        elif is_min is not None and ((val < lim) if is_min else (val > lim)):
            fails.append(f"{key} {val:.4g} {'<' if is_min else '>'} {lim:g}")
    return fails + _rho_failures(m, th)


def heatmap_image(maps: dict, epe_scale: float = 2.0, rho_scale: float = 0.1) -> np.ndarray:
    """RGB uint8 panel row: EPE (0..epe_scale px, turbo), |delta rho| (0..rho_scale, turbo), mask disagreement
    (grey both, red dataset only, blue Mitsuba only). Black where not compared."""
    import cv2

    def colour(err, scale):
        ok = np.isfinite(err)
        g = np.clip(np.nan_to_num(err) / scale * 255.0, 0, 255).astype(np.uint8)
        rgb = cv2.applyColorMap(g, cv2.COLORMAP_TURBO)[..., ::-1].copy()
        rgb[~ok] = 0
        return rgb

    a, b = maps["mask_ds"], maps["mask_mi"]
    mask_rgb = np.zeros(a.shape + (3,), np.uint8)
    mask_rgb[a & b] = 128
    mask_rgb[a & ~b] = (255, 0, 0)
    mask_rgb[~a & b] = (0, 0, 255)
    panels = [colour(maps["epe"], epe_scale), colour(maps["rho_err"], rho_scale), mask_rgb]
    h = a.shape[0]
    sep = np.full((h, 2, 3), 255, np.uint8)
    img = np.concatenate([panels[0], sep, panels[1], sep, panels[2]], axis=1)
    scale = max(1, int(np.ceil(160 / h)))       # tiny test images: enlarge so the labels fit
    img = np.repeat(np.repeat(img, scale, 0), scale, 1)
    w = a.shape[1] * scale + 2 * scale
    for i, text in enumerate([f"EPE 0-{epe_scale:g}px", f"|drho| 0-{rho_scale:g}", "mask ds/mi"]):
        cv2.putText(img, text, (i * w + 3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
    return img


# ----------------------------------------------------------------------------------------------- pooled numbers
@dataclass
class PooledCounts:
    """What the pooled ("overall") metrics need, summed instance by instance in the order checked."""

    epes: list[np.ndarray] = field(default_factory=list)     # EPE of every compared pixel
    inter: int = 0                                            # mask intersection and union, pixels
    union: int = 0
    valid_same: int = 0                                       # pixels of the union where the valid flags agree
    rho: RhoSums = field(default_factory=RhoSums)             # delta rho inside both masks

    def add(self, maps: dict, ds: Matte, mi: Matte, with_rho: bool) -> None:
        """One instance's error maps (compare_instance) and the two mattes they came from."""
        self.epes.append(maps["epe"][np.isfinite(maps["epe"])])
        self.inter += int((maps["mask_ds"] & maps["mask_mi"]).sum())
        u = maps["mask_ds"] | maps["mask_mi"]
        self.union += int(u.sum())
        self.valid_same += int((ds.valid == mi.valid)[u].sum())
        if with_rho:
            self.rho.merge(maps["rho"])

    def metrics(self, per_instance: list[dict]) -> dict:
        return pooled_metrics(per_instance, self.epes, self.inter, self.union, self.valid_same, self.rho)


# ----------------------------------------------------------------------------------------------- dataset check
RHO_KEYS = ("max_rho_bias", "rho_mae_margin", "rho_mae_tolerance", "max_rho_outliers", "max_rho_mae")
RHO_METRICS = ("rho_px", "rho_mae", "rho_bias_px", "rho_bias", "rho_bias_sigma", "rho_mae_inliers", "rho_mae_expected",
               "rho_outlier_frac")


def check_instance(scene: InstanceScene, heatmap_dir: Path, thresholds: dict, scope: str, *, rho_spp: int,
                   rho_samples: int | None, max_depth: int, tir: str, seed: int,
                   variant: str) -> tuple[dict, dict, Matte, Matte]:
    """Rebuild one instance in Mitsuba, compare, write its heatmap: (report row, error maps, dataset matte,
    Mitsuba matte). rho_samples: the dataset's rho samples (None: the instance's record). The row's `failures`
    are the thresholds it fails (none checked with scope "overall")."""
    from .. import io

    inst = scene.inst
    ds = bop.read_matte(inst)
    mi, trace_s, rho_s = mitsuba_matte(scene, ds, rho_spp=rho_spp, max_depth=max_depth,
                                       tir_reflects=tir == "reflect", seed=seed, variant=variant)
    n_ds = rho_samples or scene.rho_samples or 1
    m, maps = compare_instance(ds.flow, ds.valid, ds.mask, ds.rho, mi.flow, mi.valid, mi.mask, mi.rho,
                               rho_samples=(n_ds, max(rho_spp, 1)))
    if rho_spp <= 0:
        m.update(dict.fromkeys(RHO_METRICS))
    fails = threshold_failures(m, thresholds) if scope == "instance" else []
    heat = heatmap_dir / f"{inst.name.replace('/', '_')}.png"
    io.write_png(heat, heatmap_image(maps))
    row = dict(m, instance=inst.name, obj_id=inst.obj_id, ior=scene.ior, screen_depth_mm=scene.screen_depth_mm,
               rho_samples_dataset=n_ds if rho_spp > 0 else None, trace_s=round(trace_s, 3), rho_s=round(rho_s, 3),
               heatmap=str(heat), failures=fails, passed=not fails)
    return row, maps, ds, mi


def _require_rho_samples(scenes: list[InstanceScene]) -> None:
    """The rho check needs the dataset's sample count: refuse, before rendering, an instance that lacks it."""
    for s in scenes:
        if s.rho_samples is None:
            raise InputError(s.inst.json_path("scene_rfa"), f"image {s.inst.im_id} instance {s.inst.gt_index}: "
                             "no renderer.rho_samples (the rho check judges rho against the noise of its sample "
                             "count); give --dataset-rho-samples N, or --rho-samples 0 to skip rho")


def crosscheck_dataset(dataset, heatmap_dir, split: str | None = None, views: int | None = None,
                       thresholds: dict | None = None, scope: str = "instance", rho_spp: int = 1024,
                       max_depth: int = 16, tir: str = "stop", variant: str = "auto", seed: int = 0,
                       log: Callable[[str], None] | None = print, progress: bool = True,
                       rho_samples: int | None = None, device: str = "auto") -> dict:
    """Cross-check every instance of `dataset` (or of one split; the first `views` images of each split): the
    report dict the command writes as JSON (format crosscheck/2), with per-instance rows and the pooled numbers.

    thresholds: DEFAULT_THRESHOLDS' keys (missing ones take the default; None skips one; rho is not judged with
    rho_spp <= 0). scope "instance": every instance and the pooled numbers must pass; "overall": the pooled ones.
    tir "stop" (as Cycles' Refraction BSDF: the matte marks those pixels invalid) or "reflect". rho_samples: the
    samples of the dataset's rho (default: each instance's scene_rfa.json renderer.rho_samples). variant and
    device: mitsuba_setup.select_variant (auto: cuda_ad_rgb on an NVIDIA GPU, else the CPU's). Heatmaps go to
    `heatmap_dir`; `log` gets the start line.
    """
    from ..progress import bar

    th = {k: (thresholds or {}).get(k, v) for k, v in DEFAULT_THRESHOLDS.items()}
    if rho_spp <= 0:
        th.update(dict.fromkeys(RHO_KEYS))
    scenes = read_instance_scenes(dataset, split, views)
    if rho_spp > 0 and rho_samples is None:
        _require_rho_samples(scenes)
    used = select_variant(variant, device)
    if log is not None:
        log(f"crosscheck: {len(scenes)} instances, Mitsuba variant {used}"
            + (f" (libLLVM {libllvm_in_use(used)})" if used.startswith("llvm") else ""))
    rows, pool = [], PooledCounts()
    for scene in bar(scenes, desc="crosscheck", unit="inst", file=sys.stderr, enabled=progress):
        row, maps, ds, mi = check_instance(scene, Path(heatmap_dir), th, scope, rho_spp=rho_spp,
                                           rho_samples=rho_samples, max_depth=max_depth, tir=tir, seed=seed,
                                           variant=used)
        rows.append(row)
        pool.add(maps, ds, mi, with_rho=rho_spp > 0)
    overall = pool.metrics(rows)
    overall_fails = threshold_failures(overall, th)
    return {"format": "crosscheck/2", "dataset": str(dataset), "variant": used, "libllvm": libllvm_in_use(used),
            "rho_spp": rho_spp, "rho_samples_dataset": rho_samples, "rho_outlier_z": RHO_OUTLIER_Z,
            "max_depth": max_depth, "tir": tir, "scope": scope, "thresholds": th,
            "passed": not overall_fails and all(r["passed"] for r in rows),
            "overall": dict(overall, failures=overall_fails), "instances": rows}


# ----------------------------------------------------------------------------------------------- table, command
def _fmt(v, spec=".3f"):
    return "-" if v is None else format(v, spec)


def _row(name, m, status):
    return (f"{name:<34} {m['compared_px']:>7} {_fmt(m['epe_median']):>7} {_fmt(m['epe_p95']):>7} "
            f"{_fmt(m['epe_max'], '.2f'):>7} {_fmt(m['frac_epe_lt_0.5']):>6} {_fmt(m['frac_epe_lt_1']):>6} "
            f"{_fmt(m['mask_iou'], '.4f'):>7} {_fmt(m['valid_agreement']):>6} "
            f"{_fmt(m.get('rho_mae_inliers'), '.4f'):>7} {_fmt(m.get('rho_mae_expected'), '.4f'):>7} "
            f"{_fmt(m.get('rho_bias'), '+.4f'):>8} {_fmt(m.get('rho_outlier_frac'), '.4f'):>7}  {status}")


# rhoMAE: the inliers' MAE (judged against rhoExp, the MAE of sample noise alone); rhoOut: the outlier fraction
HEADER = (f"{'instance':<34} {'px':>7} {'med':>7} {'p95':>7} {'max':>7} {'<0.5':>6} {'<1':>6} "
          f"{'IoU':>7} {'valid':>6} {'rhoMAE':>7} {'rhoExp':>7} {'rhoBias':>8} {'rhoOut':>7}  status")


def report_table(rep: dict) -> str:
    """The command's table of a crosscheck_dataset report: one line per instance, then the pooled numbers."""
    overall = rep["overall"]
    lines = [HEADER] + [_row(r["instance"], r, "ok" if r["passed"] else "FAIL: " + "; ".join(r["failures"]))
                        for r in rep["instances"]]
    lines.append(_row("overall", overall, "FAIL: " + "; ".join(overall["failures"]) if overall["failures"] else "ok"))
    return "\n".join(lines)
