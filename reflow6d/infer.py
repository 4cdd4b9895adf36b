"""Inference API: a trained checkpoint + an RGB image + 2D boxes -> 6D poses (and the predicted mattes).

Used by `reflow6d evaluate` / `predict`. Crops are test-time Dynamic Zoom-In (no jitter), exactly as in training.
"""
from __future__ import annotations

import dataclasses
import hashlib
import io
import os
import re
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

from matting_render.errors import InputError

from .checkpoint import OBJECT_FIELDS, canonical, models_fingerprint, read_checkpoint

_UNCHECKED_WARNED: set = set()     # checkpoints already warned about (once per process)
# Predictor(runtime=...): the ONNX export run by ONNX Runtime (CPU), or PyTorch eager (the reference, any device);
# auto: onnx on the CPU (0.6-0.9x eager's time, bench/infer_speed.py) where onnxruntime imports, else torch
RUNTIMES = ("auto", "torch", "onnx")
# network outputs that predict() returns or decodes the pose from (R_allo is recomputed from rot6d)
POSE_KEYS = ("mask", "flow", "rho", "xyz", "rot6d", "site")
ONNX_EXPORT_VERSION = 1            # part of the cache file's key: bump when the exported graph changes


def _entry_diff(a: dict, b: dict) -> list[str]:
    """Keys whose values differ between two canonical models_info entries."""
    return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))


# ------------------------------------------------------------------------------------------------ runtimes
def torch_network(model, amp: str = "none"):
    """The network as Predictor runs it with runtime torch: eager under inference_mode with NHWC (channels_last)
    convolutions, which oneDNN runs faster than NCHW; weights unchanged (BatchNorm folding, TorchScript freezing:
    no measurable gain, bench/infer_speed.py). amp "bf16": under bf16 autocast, outputs back in float32 (not
    exact: bench/gpu_learner.py times it; evaluation stays float32)."""
    import torch

    model.eval().to(memory_format=torch.channels_last)
    device_type = next(model.parameters()).device.type

    def run(img, coord, obj_index) -> dict:
        with torch.inference_mode(), torch.autocast(device_type, torch.bfloat16, enabled=amp == "bf16"):
            out = model(img.contiguous(memory_format=torch.channels_last), coord, obj_index)
        return {k: v.float() for k, v in out.items()}
    return run


def resolve_runtime(runtime: str, device) -> str:
    """`runtime` (RUNTIMES) on `device` -> torch or onnx; InputError for an unknown one or onnx off the CPU."""
    if runtime not in RUNTIMES:
        raise InputError("--runtime", f"unknown runtime {runtime!r} (one of {', '.join(RUNTIMES)})")
    if runtime == "auto":
        if str(device) != "cpu":
            return "torch"
        try:
            _import_onnxruntime()
        except InputError:
            return "torch"
        return "onnx"
    if runtime == "onnx" and str(device) != "cpu":
        raise InputError("--runtime onnx", f"runs on the CPU only, not on --device {device}")
    return runtime


def _example_inputs(input_res: int, batch: int = 2):
    import torch

    n = input_res // 4
    return (torch.zeros(batch, 3, input_res, input_res), torch.zeros(batch, 2, n, n),
            torch.zeros(batch, dtype=torch.long))


def export_onnx(model, input_res: int, f) -> tuple[str, ...]:
    """Write the network (eval) as ONNX to `f` (a path or a file object), batch size dynamic, with torch's
    TorchScript-based exporter (it needs the onnx package; the dynamo exporter would also need onnxscript).
    Outputs: the POSE_KEYS the network has. Returns them."""
    import torch

    from .model import PoseOutputs

    args = _example_inputs(input_res)
    model.eval()
    with torch.no_grad():
        keys = tuple(k for k in POSE_KEYS if k in model(*args))
    names = ["img", "coord", "obj_index"]
    with warnings.catch_warnings():   # the exporter's deprecation notice and tracer warnings
        warnings.simplefilter("ignore")
        # an eval wrapper: the exporter restores the wrapper's mode afterwards, recursively
        torch.onnx.export(PoseOutputs(model, keys).eval(), args, f, dynamo=False, input_names=names,
                          output_names=list(keys), dynamic_axes={k: {0: "batch"} for k in (*names, *keys)},
                          opset_version=17)
    return keys


def _import_onnxruntime():
    # without this ONNX Runtime's telemetry writes $TMPDIR/.ses (and a database under ~/.cache) on import
    os.environ.setdefault("ORT_DISABLE_TELEMETRY", "1")
    try:
        import onnx  # noqa: F401 -- torch.onnx.export needs it
        import onnxruntime
    except ImportError as e:
        raise InputError("--runtime onnx", f"needs onnxruntime and onnx ({e}; pinned in requirements.txt, "
                                           "`make setup` installs them; pip: the [onnx] extra)") from None
    return onnxruntime


def onnx_session(source, threads: int, spinning: bool = False):
    """An ONNX Runtime CPU session on `source` (a file or the model's bytes), all graph optimisations on.
    spinning False: idle threads sleep instead of busy-waiting (a shared CPU, bench/infer_speed.py)."""
    ort = _import_onnxruntime()
    so = ort.SessionOptions()
    so.intra_op_num_threads, so.inter_op_num_threads = threads, 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    return ort.InferenceSession(source, so, providers=["CPUExecutionProvider"])


def onnx_cache_file(checkpoint) -> Path:
    """Where the ONNX export of `checkpoint` is kept: beside it (the temp dir where that folder is read-only), named
    by the checkpoint's sha256, torch's version and ONNX_EXPORT_VERSION, so a changed checkpoint is exported anew."""
    import torch

    checkpoint = Path(checkpoint)
    h = hashlib.sha256(f"{ONNX_EXPORT_VERSION} {torch.__version__} ".encode())
    with open(checkpoint, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    folder = checkpoint.parent
    if not os.access(folder, os.W_OK):
        folder = Path(tempfile.gettempdir()) / "reflow6d-onnx"
    return folder / f"{checkpoint.name}.{h.hexdigest()[:12]}.onnx"


def _write_onnx_cache(model, input_res: int, cache: Path) -> None:
    """Export into `cache` (written whole, then renamed into place) and remove older exports of the checkpoint."""
    cache.parent.mkdir(parents=True, exist_ok=True)
    tmp = cache.with_name(f".{cache.name}.{os.getpid()}.tmp")
    try:
        export_onnx(model, input_res, str(tmp))
        os.replace(tmp, cache)
    finally:
        tmp.unlink(missing_ok=True)
    stem = re.escape(cache.name.rsplit(".", 2)[0])
    for old in cache.parent.iterdir():
        if old != cache and re.fullmatch(rf"{stem}\.[0-9a-f]{{12}}\.onnx", old.name):
            old.unlink(missing_ok=True)


class OnnxNetwork:
    """The network exported to ONNX (cached in `cache` when given, else in memory) and run by ONNX Runtime on the
    CPU; called like torch_network's function, it returns the same outputs as torch tensors."""

    def __init__(self, model, input_res: int, cache: Path | None = None, threads: int | None = None):
        import torch

        _import_onnxruntime()
        if cache is None:
            buf = io.BytesIO()
            export_onnx(model, input_res, buf)
            source = buf.getvalue()
        else:
            if not cache.is_file():
                _write_onnx_cache(model, input_res, cache)
            source = str(cache)
        self.session = onnx_session(source, threads or torch.get_num_threads())
        self.inputs = [i.name for i in self.session.get_inputs()]   # the exporter drops inputs the graph ignores
        self.keys = [o.name for o in self.session.get_outputs()]

    def __call__(self, img, coord, obj_index) -> dict:
        import torch

        from .geometry import rot6d_to_matrix

        feed = {"img": img.contiguous().numpy(), "coord": coord.numpy(), "obj_index": obj_index.numpy()}
        out = dict(zip(self.keys, map(torch.from_numpy, self.session.run(None, {k: feed[k] for k in self.inputs}))))
        out["R_allo"] = rot6d_to_matrix(out["rot6d"])
        return out


def resolve_device(device: str = "auto") -> str:
    """--device: auto (CUDA when present, else the CPU), cpu, cuda or cuda:N, as `train` resolves it."""
    import torch

    if str(device) == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return str(device)


class Predictor:
    """Holds one model; `predict` runs all boxes of an image as one batch."""

    def __init__(self, model, cfg, obj_ids, device="cpu", t_unit: float = 1000.0, objects: dict | None = None,
                 path=None, runtime: str = "auto"):
        self.model, self.cfg, self.obj_ids = model, cfg, [int(o) for o in obj_ids]
        self.device, self.t_unit = device, t_unit
        self.objects = dict(objects or {})     # the checkpoint's OBJECT_FIELDS ({} for an old checkpoint)
        self.path = path                       # the checkpoint file, to name in messages
        self.runtime = resolve_runtime(runtime, device)
        # the network as predict() runs it: outputs within 1e-4 of eager's (tests/test_infer_speed_paths.py)
        self._network, self._runtime_asked = torch_network(model), runtime
        self._onnx_pending = self.runtime == "onnx"

    @property
    def network(self):
        """The network as predict() runs it. The ONNX export is made on first use, so a run refused before its
        first prediction leaves no .onnx behind."""
        if self._onnx_pending:
            self._onnx_pending = False
            try:
                self._network = OnnxNetwork(self.model, self.cfg.data.input_res,
                                            onnx_cache_file(self.path) if self.path else None)
            except Exception as e:  # noqa: BLE001 -- auto: a network the exporter cannot take runs in PyTorch
                if self._runtime_asked != "auto":
                    raise
                print(f"warning: ONNX export failed ({type(e).__name__}: {str(e).splitlines()[0][:200]}); "
                      "running the network in PyTorch", file=sys.stderr)
                self.runtime = "torch"
        return self._network

    @network.setter
    def network(self, fn):   # another way to run the model (bench/gpu_learner.py: AMP)
        self._network, self._onnx_pending = fn, False

    @classmethod
    def from_checkpoint(cls, path, device: str = "cpu", runtime: str = "auto") -> Predictor:
        """The checkpoint's network (a training checkpoint or its export) on `device` (resolve_device), run by
        `runtime` (RUNTIMES; onnx: exported once into onnx_cache_file)."""

        from .config import config_from_checkpoint
        from .model import ReFlow6D

        path, device = Path(path), resolve_device(device)
        if not path.is_file():
            raise InputError(path, "checkpoint not found")
        st = read_checkpoint(path, device)
        if not isinstance(st, dict) or {"config", "obj_ids", "state_dict"} - set(st):
            raise InputError(path, "not a reflow6d checkpoint (needs config, obj_ids, state_dict)")
        cfg = config_from_checkpoint(st["config"], path)
        # the state dict holds every weight: no pretrained or backbone file is needed (nor looked for) here
        bare = dataclasses.replace(cfg.model, pretrained=False, backbone_ckpt="")
        model = ReFlow6D(bare, cfg.data.input_res, n_objects=len(st["obj_ids"]))  # xyz boxes: state dict
        try:
            model.load_state_dict(st["state_dict"])
        except RuntimeError:   # the network's layout changed since (an older version of reflow6d)
            raise InputError(path, "the checkpoint's network does not match this version of reflow6d's "
                                   "(head, class-aware outputs): retrain it") from None
        model.to(device)
        p = cls(model, cfg, st["obj_ids"], device, float(st.get("t_unit", 1000.0)),
                {k: st[k] for k in OBJECT_FIELDS if k in st}, path, runtime)
        p.iteration = int(st.get("iteration", 0))
        return p

    def check_objects(self, infos: dict, models_info_path, names: dict | None = None, names_path=None) -> None:
        """Refuse a models_info (`infos`, read from `models_info_path`) or an objects.yaml (`names`, from
        `names_path`) whose objects are not the checkpoint's: one InputError naming the file and what differs (a
        trained object missing, its models_info entry changed, another name). Objects of the file that the
        checkpoint was not trained on are fine. A checkpoint saved before the fields existed cannot be checked:
        one warning on stderr per checkpoint, and it is used as it is."""
        ck = f"checkpoint {self.path}" if self.path else "the checkpoint"
        if "models_info_sha256" not in self.objects:
            key = str(self.path)
            if key not in _UNCHECKED_WARNED:
                _UNCHECKED_WARNED.add(key)
                print(f"warning: {self.path}: checkpoint stores no object names / models_info fingerprint (saved "
                      "before they were recorded); cannot check that the dataset's objects are the ones it was "
                      "trained on", file=sys.stderr)
            return
        missing = [o for o in self.obj_ids if o not in infos]
        if missing:
            raise InputError(models_info_path, f"lacks object(s) {missing} of {ck} (trained on {self.obj_ids}; "
                                               f"this file has {sorted(infos)})")
        here = {o: canonical(infos[o]) for o in self.obj_ids}
        if models_fingerprint(here) != self.objects["models_info_sha256"]:
            stored = self.objects.get("models_info", {})
            diffs = [f"obj {o}: {', '.join(_entry_diff(stored[o], here[o]))}" for o in self.obj_ids
                     if o in stored and _entry_diff(stored[o], here[o])]
            raise InputError(models_info_path, f"models differ from those {ck} was trained on ("
                                               f"{'; '.join(diffs) or 'models_info sha256 differs'})")
        trained = self.objects.get("obj_names", {})
        renamed = [f"obj {o} is {names[o]!r} here, {trained[o]!r} in {ck}" for o in self.obj_ids
                   if o in trained and o in (names or {}) and names[o] != trained[o]]
        if renamed:
            raise InputError(names_path, "; ".join(renamed))

    def predict(self, rgb: np.ndarray, K: np.ndarray, boxes: list, obj_ids: list[int]) -> list[dict]:
        """rgb HxWx3 uint8 RGB, K 3x3, boxes [(x, y, w, h)] px (BOP bbox_visib style), one obj_id per box.
        Returns per box {"R" 3x3 float64, "t" (3,) mm, "score", "time" s, "maps": {"mask" hxw, "flow" hxwx2,
        "rho" hxw}} (maps absent from the model, e.g. the geometric baseline's flow, are 0/1). "flow" is in
        output-map pixels (an n x n map, n = input_res / 4): the network regresses it in those units, as
        reflow6d.data's flow targets are, so it is returned as predicted; times side / n for full-image pixels."""
        from .data import crop_for_inference
        from .model import input_normalisation

        if len(boxes) != len(obj_ids):
            raise ValueError("predict: one obj_id per box")
        unknown = [o for o in obj_ids if int(o) not in self.obj_ids]
        if unknown:
            raise InputError("obj_ids", f"objects {unknown} not in this checkpoint (trained on {self.obj_ids})")
        if not boxes:
            return []
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise InputError("rgb", f"expected HxWx3 uint8, got {rgb.shape} {rgb.dtype}")
        t0 = time.perf_counter()
        norm = input_normalisation(self.cfg.model)
        crops = [crop_for_inference(rgb, b, self.cfg.data.input_res, self.cfg.data.pad_scale, norm) for b in boxes]
        return self.predict_crops(crops, K, rgb.shape[1::-1], obj_ids, t0)

    def predict_crops(self, crops: list, K: np.ndarray, image_wh, obj_ids: list[int], t0: float | None = None
                      ) -> list[dict]:
        """`predict` from crops already cut (reflow6d.data.crop_for_inference's tuples, e.g. from a pack's test
        windows) of one W x H image (`image_wh`). `t0`: when the image's work started (its time per box)."""
        import torch

        from .data import crop_pixel_to_image
        from .model import decode_pose

        t0 = time.perf_counter() if t0 is None else t0
        n = self.cfg.data.input_res // 4
        W, H = image_wh
        coords = [(crop_pixel_to_image(n, c, s) / np.array([W, H])).transpose(2, 0, 1) for _, c, s, _ in crops]
        f = lambda a: torch.as_tensor(np.stack(a), dtype=torch.float32, device=self.device)  # noqa: E731
        img = f([c[0] for c in crops])
        B = len(crops)
        Kt = torch.as_tensor(np.asarray(K, np.float64), dtype=torch.float32, device=self.device).expand(B, 3, 3)
        out = self.network(img, f(coords), torch.tensor([self.obj_ids.index(int(o)) for o in obj_ids],
                                                        device=self.device))
        with torch.inference_mode():
            R, t = decode_pose(out, Kt, f([c[1] for c in crops]), f([c[3] for c in crops]),
                               f([np.float64(c[2]) for c in crops]), n, self.t_unit)
        mask = out["mask"][:, 0].float().cpu().numpy()     # waits for the device: the time below is all of it
        dt = (time.perf_counter() - t0) / B
        flow = (out["flow"].permute(0, 2, 3, 1).cpu().numpy() if "flow" in out      # output-map pixels
                else np.zeros(mask.shape + (2,), np.float32))
        rho = out["rho"][:, 0].cpu().numpy() if "rho" in out else np.ones_like(mask)
        res = []
        for b in range(B):
            fg = mask[b] > 0.5
            res.append({"R": R[b].cpu().numpy().astype(np.float64), "t": t[b].cpu().numpy().astype(np.float64),
                        "score": float(mask[b][fg].mean()) if fg.any() else 0.0, "time": dt,
                        "maps": {"mask": mask[b], "flow": flow[b], "rho": rho[b]}})
        return res
