"""Issue 13's targets in one table, from the JSONs the benches wrote under bench/results/ (run them first:
`make bench`). Before / after are from the same run of each bench where the old path still exists (behind a
flag or option); the issue's own numbers are quoted beside them.

    .venv/bin/python bench/summary.py [--out bench/results/summary.json]
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def load(name: str) -> dict | None:
    path = RESULTS / f"{name}.json"
    return json.loads(path.read_text()) if path.is_file() else None


def matte_rows(rows: list) -> list:
    by = {(r["mesh"], r["recipe"]): r for r in rows}
    out = []
    for mesh, issue_s in (("sphere", 1.89), ("bottle", 2.12)):
        now, before = by.get((mesh, "this project")), by.get((mesh, "before issue 13"))
        if not (now and before):
            continue
        out.append((f"1. matte, one 640x480 view, {mesh} (s)", issue_s, before["view_s"], now["view_s"], "<= 1.0",
                    now["view_s"] <= 1.0))
        if "epe_median" in now:
            out.append((f"1. flow EPE median, {mesh} (px)", 0.106, before["epe_median"], now["epe_median"],
                        "<= 0.11", now["epe_median"] <= 0.11))
        out.append((f"1. rho MAE, {mesh} (rho samples {before['rho_samples']} -> {now['rho_samples']})", None,
                    before["rho_mae"], now["rho_mae"], "not above before", now["rho_mae"] <= before["rho_mae"]))
        out.append((f"1. |rho bias|, {mesh}", None, abs(before["rho_bias"]), abs(now["rho_bias"]), "<= 0.005",
                    abs(now["rho_bias"]) <= 0.005))
        more = by.get((mesh, "this project, rho 32"))
        if more:
            out.append((f"1. matte with rho 32 samples, {mesh}: s / rho MAE", None, None,
                        f"{more['view_s']:.2f} / {more['rho_mae']:.4f}", "", None))
    return out


def decode_rows(d: dict) -> list:
    r = next((r for r in d["rows"] if r["case"].startswith("render layout")), None)
    if r is None:
        return []
    return [("2. decode, one 1280x720 view, 42 frames (s)", 0.6, r["before_s"], r["after_s"], "<= 0.15",
             r["after_s"] <= 0.15)]


def dataset_rows(d: dict) -> list:
    out = []
    for config, issue in (("tod", 759), ("trans32k6d", 1201)):
        rows = [r for r in d["rows"] if r["config"] == config]
        before = [r for r in rows if r["recipe"] == "before issue 13" and r["workers"] == 1]
        now = [r for r in rows if r["recipe"] == "now"]
        if not (before and now):
            continue
        best = max(now, key=lambda r: r["views_per_hour"])
        target = ">= 1200" if config == "tod" else ""
        out.append((f"3. views / hour, {config} {best['width']}x{best['height']}, every output "
                    f"(workers {best['workers']})", issue, before[0]["views_per_hour"], best["views_per_hour"],
                    target, best["views_per_hour"] >= 1200 if config == "tod" else None))
    tabletop = [r for r in d["rows"] if r["config"] == "tod_tabletop"]   # issue 14
    before = [r for r in tabletop if r["recipe"] != "now"]
    now = [r for r in tabletop if r["recipe"] == "now"]
    if now:
        best = max(now, key=lambda r: r["views_per_hour"])
        out.append((f"issue 14: views / hour, tod_tabletop {best['width']}x{best['height']}, "
                    f"{best['objects_per_image']} glass + {best['distractors']} distractors and their mattes "
                    f"(workers {best['workers']})", None,
                    max(r["views_per_hour"] for r in before) if before else None, best["views_per_hour"], ">= 400",
                    best["views_per_hour"] >= 400))
    return out


def inference_rows(d: dict) -> list:
    rows = {(r["input_res"], r["head_channels"], r["option"]): r for r in d["inference"]}
    eager = rows.get((256, 256, "eager (reference)"))
    ort = rows.get((256, 256, "predict, runtime onnx")) or rows.get((256, 256, "onnxruntime (default on the CPU)"))
    out = []
    if eager and ort:
        out.append(("4. inference per 256 crop, 256-channel head (ms)", 87, eager["ms"], ort["ms"], "<= 50",
                    ort["ms"] <= 50))
    for t in d.get("training", []):
        out.append((f"5. training it/s, input {t['input_res']}, head {t['head_channels']}, batch {t['batch']}: "
                    "step / with loader", None, None,
                    f"{t['step_it_per_s']:.2f} / {t['it_per_s_with_loader']:.2f}", "", None))
    return out


def fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4f}" if abs(v) < 1 else f"{v:.2f}" if abs(v) < 100 else f"{v:.0f}"
    return str(v)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(RESULTS / "summary.json"))
    args = ap.parse_args()
    rows, missing = [], []
    for name, make in (("render_matte", lambda d: matte_rows(d["rows"])), ("decode_speed", decode_rows),
                       ("render_dataset", dataset_rows), ("infer_speed", inference_rows)):
        d = load(name)
        if d is None:
            missing.append(name)
        else:
            rows += make(d)
    print("| target | issue's number | before (same run) | after | target | met |")
    print("| --- | --- | --- | --- | --- | --- |")
    for what, issue, before, after, target, met in rows:
        ok = "-" if met is None else "yes" if met else "no"
        print(f"| {what} | {fmt(issue)} | {fmt(before)} | {fmt(after)} | {target} | {ok} |")
    if missing:
        print("not run yet: " + ", ".join(f"bench/{m}.py" for m in missing))
    Path(args.out).write_text(json.dumps({"rows": [dict(zip(("target", "issue", "before", "after", "goal", "met"), r))
                                                   for r in rows], "missing": missing}, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
